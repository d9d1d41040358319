"""Defaults shared by the engine and the Blender properties. Plain numbers, no imports: the
extension reads them when Blender registers it, before torch may be installed."""

FIT_STEPS = 300  # the fit's step budget
FIT_POINTS_PER_STEP = 12288  # 16384 fit 5-10 % closer but took 40-43 s here (issue 6 target 40 s)
REFIT_STEPS = 200  # the texture refit's step budget (it stops earlier on a plateau)
GROUND_TRUTH_MB = 16  # per scan, for training, fits and evaluation alike: ~0.5M points, plenty for 20k-point steps
EXTRACT_PADDING = 0.1  # m around the body's bounds for the extraction grid (clothing, hair)
