"""Taichi kernels of taichi-bone (installed from the top-level ``kernels/`` folder as ``taichi_bone.kernels``).

* ``cells``: the equations of the cell populations and fbm: rates, sources, Jacobian (docs/model.md §2-§6);
* ``schemes``: the integration schemes that advance them, one launch per interval (docs/model.md §11);
* ``mechanics``: Mori-Tanaka homogenisation, deterministic section sums and SEDs (docs/model.md §7-§8);
* ``stimulus``: the mechanical stimulus and its couplings (docs/model.md §9);
* ``probe``: a calibration kernel of the runtime (finds Taichi's CPU worker threads).
"""
