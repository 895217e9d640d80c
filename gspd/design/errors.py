"""The design's error, importable without the solvers (the CLI catches it for every command)."""


class SynthesisError(RuntimeError):
    """The design cannot be done as asked: the reason names the channel or condition."""
