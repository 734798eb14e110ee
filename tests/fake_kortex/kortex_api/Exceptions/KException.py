class KException(Exception):
    """Base of the Kortex API's exceptions."""
