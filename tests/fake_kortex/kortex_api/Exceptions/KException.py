class KException(Exception):
    """Base of the Kortex API's exceptions; `description` is the text the arm or the client gave."""

    def __init__(self, description: str = ""):
        super().__init__(description)
        self.description = description
