"""tiltup plants: vehicle files, the paper's reduced model, the multibody plant, the IMU and linearisation.

Nothing in this package imports ``controllers`` or ``verification``.
"""
