"""taichi-bone: the Lerebours, Buenzli, Scheiner & Pivonka (2016) multiscale mechanobiological
model of bone remodelling at the human femoral mid-shaft, on Taichi kernels.

Importing the package never initialises Taichi; call :func:`taichi_bone.runtime.init` once per
process (the command line and ``tests/conftest.py`` do); it also sets the process environment
(:func:`taichi_bone.runtime.set_environment`), which importing the package leaves alone.
"""

__version__ = "0.1.0"

PAPER_CITATION = (
    "Lerebours C, Buenzli PR, Scheiner S, Pivonka P (2016) A multiscale mechanobiological model of "
    "bone remodelling predicts site-specific bone loss in the femur during osteoporosis and "
    "mechanical disuse. Biomech Model Mechanobiol 15:43-67. doi:10.1007/s10237-015-0705-x"
)
