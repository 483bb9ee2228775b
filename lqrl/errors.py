"""The one exception type for bad user input (config, CLI arguments, CSV files, checkpoints),
and the bound on how much of an input a message may echo."""

__all__ = ["InputError", "shorten"]


class InputError(ValueError):
    """Bad input from the user; its message names what is wrong and what is allowed.

    The CLI turns it into one line on stderr and exit code 2, never a traceback.
    """


def shorten(text: str, limit: int = 80) -> str:
    """`text` on one line, cut in the middle to at most `limit` characters, so a message never
    repeats a huge or binary input in full."""
    flat = " ".join(repr(text)[1:-1].split()) if not text.isprintable() else " ".join(text.split())
    if len(flat) <= limit:
        return flat
    keep = (limit - 3) // 2
    return f"{flat[:keep]}...{flat[len(flat) - keep :]}"
