"""The one exception type for bad user input (config, CLI arguments, CSV files, checkpoints)."""


class InputError(ValueError):
    """Bad input from the user; its message names what is wrong and what is allowed.

    The CLI turns it into one line on stderr and exit code 2, never a traceback.
    """
