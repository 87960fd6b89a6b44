"""Taichi kernels of taichi-bone (installed from the top-level ``kernels/`` folder as ``taichi_bone.kernels``).

* ``cells``: the equations of the cell populations and fbm: rates, sources, Jacobian (MODEL_SPEC §2-§6);
* ``schemes``: the integration schemes that advance them, one launch per interval (MODEL_SPEC §11);
* ``mechanics``: Mori-Tanaka homogenisation, deterministic section sums and SEDs (MODEL_SPEC §7-§8);
* ``stimulus``: the mechanical stimulus and its couplings (MODEL_SPEC §9);
* ``probe``: a calibration kernel of the runtime (finds Taichi's CPU worker threads).
"""
