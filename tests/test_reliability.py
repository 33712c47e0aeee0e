"""Issue 11: interrupts, half-written outputs, output locations, options a command would ignore,
and sizes bounded before allocating. One test (or a few) per defect of the issue; each failed on
the code before the fix. The two SIGINT tests run a real ``kneesim simulate`` child on a
15 x 9 grid (~10 s each, mostly start-up)."""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from kneesim.cli.main import main
from kneesim.dynamics.result import SimulationResult

KNEESIM = [sys.executable, "-c", "import sys; from kneesim.cli.main import main; sys.exit(main())"]
CHILD = ["simulate", "--grid", "15x9", "--samples-per-cycle", "101"]


def _tiny(status="ok", message="", n=11) -> SimulationResult:
    t = np.linspace(0.0, 1.0, n)
    return SimulationResult(t, np.zeros((n, 6)), np.ones((n, 6)), np.ones((n, 3)), solver="earlier",
                            status=status, message=message, settings={"period_s": 1.0})


def _earlier_result(out: Path, **kw) -> dict[str, bytes]:
    """A complete result in ``out`` (the files of kneesim simulate), and its bytes per file."""
    from kneesim.dynamics.output import write_simulation_outputs

    write_simulation_outputs(_tiny(**kw), out)
    (out / "machine.csv").write_text("earlier\n")
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def _spawn(out: Path, *extra: str):
    # SIGINT's default disposition in the child, whatever this test runner inherited (a
    # background job may ignore SIGINT, and the child would inherit that)
    return subprocess.Popen([*KNEESIM, *CHILD, *extra, "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _interrupt_and_check(p, out: Path, before: dict[str, bytes]):
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    err = stderr.decode()
    # both streams' ends: a progress bar fills stderr (an exit 1 in CI once showed only that)
    assert p.returncode == 130, (p.returncode, stdout.decode()[-2000:], err.replace("\r", "\n")[-3000:])
    assert "kneesim: interrupted" in err and "diverged" not in err + stdout.decode()
    assert "Traceback" not in err
    # the complete earlier result survives, byte for byte, and nothing half-written is left
    assert {q.name: q.read_bytes() for q in sorted(out.iterdir())} == before


def test_ctrl_c_during_integration_exits_130_not_diverged(tmp_path):
    """Was: exit 1, "simulation diverged: (at t=0.595 s)", the earlier run overwritten."""
    out = tmp_path / "run"
    before = _earlier_result(out)
    p = _spawn(out, "--cycles", "3")  # three cycles: the interrupt lands mid-integration on a fast host too
    seen = b""
    deadline = time.monotonic() + 120
    while b"simulate:" not in seen:  # the progress bar appears as the integration starts
        chunk = os.read(p.stderr.fileno(), 4096)
        assert chunk and time.monotonic() < deadline, seen.decode()
        seen += chunk
    time.sleep(0.3)  # well inside the integration of three cycles on the 15 x 9 grid
    _interrupt_and_check(p, out, before)


def test_ctrl_c_while_the_outputs_are_written_keeps_the_earlier_result(tmp_path):
    """Was: trajectory.csv and summary.json ("status": "ok") rewritten, the PNG and machine.csv
    missing. The trajectory is the first file written, the PNG (~0.5 s) comes after it."""
    out = tmp_path / "run"
    before = _earlier_result(out)
    p = _spawn(out)
    deadline = time.monotonic() + 120
    while not (glob.glob(str(out / ".kneesim-partial-*" / "trajectory.csv"))
               or (out / "trajectory.csv").read_bytes() != before["trajectory.csv"]):
        assert p.poll() is None and time.monotonic() < deadline, "the run ended before writing"
        time.sleep(0.002)
    _interrupt_and_check(p, out, before)


class _InterruptedModel:
    """The closed-form contact, and Ctrl-C arriving in its ``loads`` after ``after`` calls."""

    def __init__(self, after: int, wrapped: bool = False):
        from kneesim.contact.analytic import TwoSphereFoundation

        self.model, self.after, self.calls, self.wrapped = TwoSphereFoundation(), after, 0, wrapped

    def loads(self, pose):
        self.calls += 1
        if self.calls == self.after:
            if self.wrapped:  # as a numba dispatcher surfaces Ctrl-C that arrived while it ran
                try:
                    raise KeyboardInterrupt
                except KeyboardInterrupt as exc:
                    raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from exc
            raise KeyboardInterrupt
        return self.model.loads(pose)


def test_an_interrupt_in_the_python_contact_callback_is_no_divergence():
    """``PythonContactRHS`` keeps any exception from crossing the C boundary; an interrupt is
    re-raised as such (it was reported as a divergence with an empty reason)."""
    from kneesim.dynamics.simulate import simulate

    with pytest.raises(KeyboardInterrupt):
        simulate(_InterruptedModel(after=800), progress=False, samples_per_cycle=101)  # of ~1700


def test_an_interrupt_wrapped_by_a_compiled_call_is_still_an_interrupt(tmp_path, monkeypatch, capsys):
    """Was (CI, intermittently): Ctrl-C arriving inside a numba call of the EF model surfaced as
    "SystemError: CPUDispatcher(...) returned a result with an exception set", the run reported
    as diverged and the earlier result overwritten. Now the callback, and the command line,
    take the KeyboardInterrupt behind it; an ordinary SystemError stays an error."""
    from kneesim.cli import main as cli_main
    from kneesim.dynamics.compiled import interrupt_in
    from kneesim.dynamics.simulate import simulate

    with pytest.raises(KeyboardInterrupt):
        simulate(_InterruptedModel(after=800, wrapped=True), progress=False, samples_per_cycle=101)
    try:
        raise ValueError("plain")
    except ValueError as plain:
        assert interrupt_in(plain) is None and interrupt_in(None) is None

    def wrapped_ctrl_c(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("returned a result with an exception set") from exc

    def other_system_error(args):
        raise SystemError("something else")

    class _Parser:  # a command whose run is the function under test
        def __init__(self, func):
            self.func = func

        def parse_args(self, argv):
            return argparse.Namespace(func=self.func)

    monkeypatch.setattr(cli_main, "build_parser", lambda: _Parser(wrapped_ctrl_c))
    assert cli_main.main([]) == 130
    assert "kneesim: interrupted" in capsys.readouterr().err
    monkeypatch.setattr(cli_main, "build_parser", lambda: _Parser(other_system_error))
    with pytest.raises(SystemError, match="something else"):
        cli_main.main([])


def test_an_interrupt_that_escapes_the_callback_is_kept_not_lost():
    """A KeyboardInterrupt raised as a ctypes callback is entered escapes its try; ctypes then
    only reports it to sys.unraisablehook. Inside keeping_interrupts the callback's error
    keeps it (the next evaluation stops the integrator); other unraisable errors still reach
    the previous hook, which is back in place afterwards."""
    import ctypes
    from kneesim.dynamics.compiled import PythonContactRHS

    rhs = PythonContactRHS.__new__(PythonContactRHS)  # only its error and the hook are used
    rhs.error = None

    @ctypes.CFUNCTYPE(None)
    def escapes():
        raise KeyboardInterrupt

    @ctypes.CFUNCTYPE(None)
    def fails():
        raise ValueError("not an interrupt")

    seen, previous = [], sys.unraisablehook
    sys.unraisablehook = lambda u: seen.append(u.exc_type)
    try:
        with rhs.keeping_interrupts():
            fails()
            escapes()
        assert isinstance(rhs.error, KeyboardInterrupt) and seen == [ValueError]
        with pytest.raises(KeyboardInterrupt):
            rhs.raise_interrupt()
        escapes()  # outside the block: the previous hook again
        assert seen == [ValueError, KeyboardInterrupt]
    finally:
        sys.unraisablehook = previous


def test_build_surrogate_takes_only_a_finished_run(tmp_path, capsys):
    """--from did not look at summary.json's status: a diverged run was a baseline."""
    diverged = tmp_path / "diverged"
    _earlier_result(diverged, status="diverged", message="simulation diverged: the machine ran away")
    assert main(["build-surrogate", "--from", str(diverged), "--out", str(tmp_path / "m"), "--workers", "1",
                 "--builtin", "--grid", "15x9", "--candidates", "20", "--initial", "10", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "diverged (simulation diverged: the machine ran away)" in err and not (tmp_path / "m").exists()


def test_a_run_killed_while_its_files_are_moved_says_so_and_no_reader_takes_it(tmp_path, monkeypatch, capsys):
    """summary.json is first replaced by an "incomplete" marker; killed in the middle of the
    renames, the folder says it is unfinished, and neither read_run nor build-surrogate takes it."""
    from kneesim import _output_dir
    from kneesim.dynamics.run_folder import RunFolderError, read_run, write_run

    out = tmp_path / "run"
    _earlier_result(out)
    real_replace, calls = os.replace, []

    def dies_on_the_third(src, dst):
        calls.append(dst)
        if len(calls) == 3:
            raise OSError("killed")  # stands for SIGKILL / power loss between two renames
        real_replace(src, dst)

    monkeypatch.setattr(_output_dir.os, "replace", dies_on_the_third)
    with pytest.raises(OSError, match="killed"):
        write_run(_tiny(n=5), out)
    monkeypatch.undo()
    assert json.loads((out / "summary.json").read_text())["status"] == "incomplete"
    assert not glob.glob(str(out / ".kneesim-partial-*"))
    with pytest.raises(RunFolderError, match="did not finish"):
        read_run(out)
    assert main(["build-surrogate", "--from", str(out), "--out", str(tmp_path / "m"), "--workers", "1",
                 "--candidates", "20", "--initial", "10", "--quiet"]) == 2
    assert "did not finish" in capsys.readouterr().err
    # a diverged run is written (a result, with its message); readers take it only when asked
    write_run(_tiny(status="diverged", message="simulation diverged: the machine ran away"), out)
    with pytest.raises(RunFolderError, match="diverged"):
        read_run(out)
    assert read_run(out, accept=("ok", "diverged"))[0].status == "diverged"


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a command gets as far as building a contact model or simulating."""
    import kneesim.contact.spec as spec
    import kneesim.dynamics.simulate as sim

    def forbidden(*args, **kwargs):
        raise AssertionError("the command started work before checking its output location")

    monkeypatch.setattr(spec, "build_contact_model", forbidden)
    monkeypatch.setattr(sim, "simulate", forbidden)


@pytest.fixture
def unwritable(tmp_path):
    """A folder this process cannot write in: a read-only one, or as root (which ignores modes)
    a read-only system folder; None if there is none."""
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o555)
    found = None
    for candidate in (ro, Path("/sys")):
        try:
            os.rmdir(tempfile.mkdtemp(dir=candidate))
        except OSError:
            found = candidate
            break
    yield found
    ro.chmod(0o755)


@pytest.mark.parametrize("command", [["simulate"], ["reproduce"], ["build-surrogate", "--from", "nowhere"]])
def test_output_locations_are_checked_before_any_work(tmp_path, capsys, no_work, unwritable, command):
    """Was: FileExistsError / PermissionError tracebacks after the whole simulation."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [(a_file, "a file is in the way"), (a_file / "sub", "is a file, not a folder")]
    if unwritable is not None:
        cases.append((unwritable / "out", "cannot write in"))
    for out, message in cases:
        assert main([*command, "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("kneesim: error: --out") and message in err and str(out) in err
    # an empty --out wrote into the current folder
    with pytest.raises(SystemExit) as exc:
        main([*command, "--out", "", "--quiet"])
    assert exc.value.code == 2 and "the path is empty" in capsys.readouterr().err


@pytest.mark.parametrize("extra, named", [
    (["--modulus-mpa", "2000"], "--modulus-mpa"),
    (["--grid", "0x0"], "--grid"),
    (["--femoral", "f.stl", "--insert", "i.stl", "--units", "mm"], "--femoral, --insert, --units"),
    (["--law", "nonlinear", "--seat"], "--seat, --law"),
])
def test_ef_options_with_a_surrogate_are_refused(tmp_path, capsys, extra, named):
    """Was: silently ignored, and not recorded in the summary."""
    code = main(["simulate", "--contact", "surrogate", "--surrogate", str(tmp_path), "--out",
                 str(tmp_path / "o"), "--quiet", *extra])
    err = capsys.readouterr().err
    assert code == 2 and named in err and "would be ignored" in err
    assert not (tmp_path / "o").exists()


def test_workers_with_a_scheduler_and_builtin_with_files_are_refused(tmp_path, capsys):
    for command in (["build-surrogate", "--from", str(tmp_path)], ["reproduce"]):
        assert main([*command, "--out", str(tmp_path / "o"), "--workers", "2", "--scheduler", "tcp://x:1"]) == 2
        assert "would be ignored" in capsys.readouterr().err
    assert main(["build-surrogate", "--from", str(tmp_path), "--out", str(tmp_path / "o"), "--builtin",
                 "--femoral", "f.stl", "--insert", "i.stl", "--units", "mm"]) == 2
    assert "--builtin would be ignored" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["loads", "--pose", "0,-0.1,0,0,0,0", "--grid", "1000000x1000000"], "more than the limit of 250000"),
    (["simulate", "--grid", "1000000x1000000"], "more than the limit of 250000"),
    (["simulate", "--samples-per-cycle", "1000000000"], "more than the limit of 1000000"),
    (["simulate", "--cycles", "100000"], "more than the limit of 1000000"),
    (["build-surrogate", "--candidates", "1000000000", "--initial", "500"], "--candidates 1000000000 is more than"),
    (["build-surrogate", "--initial", "20000", "--candidates", "50000"], "--initial 20000 is more than"),
])
def test_sizes_are_bounded_before_allocating(tmp_path, capsys, argv, message):
    """Was: MemoryError traceback (7.28 TiB for --grid 1000000x1000000)."""
    if argv[0] == "build-surrogate":
        _earlier_result(tmp_path / "sim")
        argv = [argv[0], "--from", str(tmp_path / "sim"), "--builtin", *argv[1:]]
    if argv[0] != "loads":
        argv = [*argv, "--out", str(tmp_path / "o"), "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("kneesim: error:") and message in err


def test_grid_and_build_sizes_are_bounded_in_the_api():
    from kneesim.geometry.grid import MAX_ELEMENTS_PER_COMPARTMENT, flat_grid
    from kneesim.surrogate.build import MAX_CANDIDATES, BuildSettings

    with pytest.raises(ValueError, match=f"limit of {MAX_ELEMENTS_PER_COMPARTMENT}"):
        flat_grid(10.0, 10.0, (10**6, 10**6))
    with pytest.raises(ValueError, match=f"limit of {MAX_CANDIDATES}"):
        BuildSettings(n_candidates=10**9)
