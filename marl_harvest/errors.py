"""The one error type for bad input; the command line prints it as one line and exits 2."""


class HarvestError(ValueError):
    """Bad input: a file, key, instance, arm or action that breaks the contract."""
