"""The study's accuracy targets per load, as the surrogate layer needs them (the refinement's
stop test, the EF fallback's tolerance). study/bounds.py holds the whole table (motions too,
the speed-up); the surrogate layer may not import the study layer, so the load rows live here.
"""

LOAD_NAMES = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
# The seed's RMSE bounds per load: 3 N, 110 N·mm; its maximum-error bounds: 15 N, 250 N·mm.
SEED_RMSE_BOUND = {"Fx": 3.0, "Fy": 3.0, "Fz": 3.0, "Tx": 110.0, "Ty": 110.0, "Tz": 110.0}
SEED_MAX_BOUND = {"Fx": 15.0, "Fy": 15.0, "Fz": 15.0, "Tx": 250.0, "Ty": 250.0, "Tz": 250.0}
