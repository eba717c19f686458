class InvlightError(ValueError):
    """A problem with the user's input: the message names the file or field and what was wrong."""
