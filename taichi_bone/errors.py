"""Exception types. ``BadInput`` marks user errors: the CLI prints them as one sentence and exits 2."""


class BadInput(ValueError):
    """Invalid user input (file, parameter, configuration). The message names the problem and the fix."""


class UnstableStep(RuntimeError):
    """The time integrator left its stability region (non-finite or negative state, too-large substep)."""
