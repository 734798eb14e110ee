from kortex_api.Exceptions.KException import KException


class KClientException(KException):
    """An error detected on the client side (the transport, the router)."""
