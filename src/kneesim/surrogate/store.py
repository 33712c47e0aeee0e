"""A crash-safe, append-only store of finished static analyses (JSON Lines).

One job: a surrogate build killed at any moment (even SIGKILL) and started again must lose no
finished static analysis. Each result is appended as one JSON line and flushed and fsync'ed
before the next is written, so at most the line being written when the process died is lost;
on reopening, a truncated last line is dropped (and cut from the file) and every complete
record counts as done.

File layout (``static_store.jsonl``): the first line is a header
``{"kind": "header", "format": 1, "fingerprint": ...}``; the fingerprint is a hash of
everything that determines the results (contact model, design space, candidates, solver
settings), so a store from a different build is refused rather than silently mixed in. Each
further line is ``{"kind": "static", "stage": "initial"|"final", "index": i, **result}`` with the
result fields of :meth:`StaticResult.to_record`; ``index`` is the candidate's row in the
Hammersley design. Python's ``json`` writes floats with ``repr``, so values round-trip exactly
and a resumed build reproduces an uninterrupted one bit for bit.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from kneesim.surrogate.static import StaticResult

STORE_NAME = "static_store.jsonl"
STORE_FORMAT = 1


class StoreMismatchError(ValueError):
    """The store on disk belongs to a different build (or is not a store)."""


class StaticStore:
    """Append-only record of static analyses in ``path`` (see the module docstring).

    ``done`` maps candidate index -> (stage, :class:`StaticResult`) for every record on disk.
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = str(fingerprint)
        self.done: dict[int, tuple[str, StaticResult]] = {}
        self.n_dropped_partial = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() and self._read():
            self._fh = open(self.path, "a", encoding="utf-8")
        else:
            self._fh = open(self.path, "w", encoding="utf-8")
            self._write({"kind": "header", "format": STORE_FORMAT, "fingerprint": self.fingerprint})

    def _read(self) -> bool:
        """Load the records on disk; False if there is not even a complete header (start over)."""
        data = self.path.read_bytes()
        good_end = data.rfind(b"\n") + 1  # bytes after the last newline are a partial record
        lines = data[:good_end].decode("utf-8").splitlines()
        if good_end < len(data):
            self.n_dropped_partial = 1
            with open(self.path, "r+b") as fh:  # cut the partial line so appends stay line-aligned
                fh.truncate(good_end)
                fh.flush()
                os.fsync(fh.fileno())
        if not lines:
            return False  # killed while writing the header: nothing was stored yet
        try:
            header = json.loads(lines[0])
        except json.JSONDecodeError as exc:
            raise StoreMismatchError(f"{self.path}: line 1 is not a store header ({exc})") from exc
        if header.get("kind") != "header" or header.get("format") != STORE_FORMAT:
            raise StoreMismatchError(f"{self.path}: not a kneesim static-analysis store (format {STORE_FORMAT})")
        if header.get("fingerprint") != self.fingerprint:
            raise StoreMismatchError(
                f"{self.path} holds static analyses of a different build (other contact model, "
                "baseline, candidates or solver settings); use another output folder or delete it"
            )
        for lineno, line in enumerate(lines[1:], start=2):
            try:
                rec = json.loads(line)
                self.done[int(rec["index"])] = (str(rec["stage"]), StaticResult.from_record(rec))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise StoreMismatchError(f"{self.path}: line {lineno} is corrupt ({exc}); it is not a cut-off last line") from exc
        return True

    def _write(self, rec: dict) -> None:
        self._fh.write(json.dumps(rec, allow_nan=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def append(self, stage: str, index: int, result: StaticResult) -> None:
        """Record one finished analysis durably (flush + fsync) before returning."""
        self._write({"kind": "static", "stage": stage, "index": int(index), **result.to_record()})
        self.done[int(index)] = (stage, result)

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
