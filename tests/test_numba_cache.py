"""Stale numba caches are deleted when any kneesim source changes (kneesim._numba_cache)."""

from kneesim._numba_cache import DIGEST_NAME, invalidate_stale_caches, sources_digest


def _package(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub" / "__pycache__").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    return pkg


def _caches(pkg):
    for name in ("sub/__pycache__/b.f-1.py311.nbi", "sub/__pycache__/b.f-1.py311.1.nbc"):
        (pkg / name).write_bytes(b"cache")
    return sorted(p.name for p in pkg.rglob("*.nb?"))


def test_caches_go_when_any_source_changes_and_stay_otherwise(tmp_path):
    pkg = _package(tmp_path)
    assert len(_caches(pkg)) == 2
    # no digest yet: caches of unknown origin are removed, the digest written
    assert invalidate_stale_caches(pkg) == 2
    assert (pkg / "__pycache__" / DIGEST_NAME).read_text() == sources_digest(pkg)
    # unchanged sources: caches kept
    _caches(pkg)
    assert invalidate_stale_caches(pkg) == 0 and len(list(pkg.rglob("*.nb?"))) == 2
    # an edit in ANOTHER module than the cached one invalidates them too
    (pkg / "a.py").write_text("x = 3\n")
    assert invalidate_stale_caches(pkg) == 2 and not list(pkg.rglob("*.nb?"))
    # a new module changes the digest as well
    before = sources_digest(pkg)
    (pkg / "c.py").write_text("")
    assert sources_digest(pkg) != before


def test_the_installed_package_is_marked_current():
    from pathlib import Path

    import kneesim

    root = Path(kneesim.__file__).resolve().parent
    marker = root / "__pycache__" / DIGEST_NAME
    assert marker.read_text() == sources_digest(root)
