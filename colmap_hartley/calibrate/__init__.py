"""The calibrate stage (`stage.calibrate`): a lens per image, then a focal length per image or camera.

Pairs: `pairs` (every pair's robust F). The lens: `radial` (the model), `lens_residual` (a pair's
residual through two lenses), `distortion_pair` (a pair's kappas), `distortion_pool` (one kappa per
image), `distortion_options`. The focal lengths: `pair_focals` (Hartley per pair, bootstrap),
`focal_fit` (the joint fit), `camera_sharing`, `principal` (principal-point priors), `focal_lengths`
(`focal_lengths_from_pairs`: the `Calibration`), `calibration_options`; `pair_blocks` (the normal
equations both fits share).
"""
