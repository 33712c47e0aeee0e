"""Shared fixtures. ``dm_dir``: the shared real CR implant (metres; its files' x points
posterior and z medial, hence ``DM_AXES``), which CI copies beside the clone as
``<clone>/../shared``."""

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DM_AXES = "-x,+y,-z"  # kneesim (x, y, z) = file (-x, y, -z): ../shared/data/README.md


@pytest.fixture(scope="session")
def dm_dir() -> Path:
    """Folder with femoral_component_contact.stl and tibial_insert_contact.stl; skips if absent."""
    path = REPO_ROOT.parent / "shared" / "data" / "grand_challenge_dm"
    if not (path / "femoral_component_contact.stl").is_file():
        pytest.skip(f"shared real implant not found at {path} (expected beside the repository)")
    return path


def numpy_pipeline_loads(model, poses):
    """The surrogate's six loads (m, 6) at ``poses`` (m, 6) by the numpy ``Kriging.predict`` of
    its models, stage by stage: the independent oracle of the packed pipeline (either pipeline)."""
    w = model.reduced_poses(poses)
    fy, tx = model.forward["Fy"].predict(w), model.forward["Tx"].predict(w)
    if model.pipeline == "direct":
        return np.column_stack([model.forward[n].predict(w) for n in ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")])
    z = np.column_stack([fy, tx, np.asarray(poses)[:, [0, 2, 4, 5]]])
    return np.column_stack([model.inverse["Fx"].predict(z), fy, model.inverse["Fz"].predict(z), tx,
                            model.inverse["Ty"].predict(z), model.inverse["Tz"].predict(z)])
