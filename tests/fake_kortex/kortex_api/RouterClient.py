import logging


class RouterClientSendOptions:
    """Per-call options; the API's defaults: andForget False, delay_ms 0, timeout_ms 10000."""

    __slots__ = ("andForget", "delay_ms", "timeout_ms")

    def __init__(self):
        self.andForget = False
        self.delay_ms = 0
        self.timeout_ms = 10000

    def getTimeoutInSecond(self) -> float:
        return self.timeout_ms / 1000.0


class RouterClient:
    """Every call is one frame written with `transport.send`, then the arm's answer (or an error, or
    concurrent.futures.TimeoutError when none came within the call's timeout)."""

    def __init__(self, transport, errorCallback=None):
        self.transport = transport
        self.errorCallback = errorCallback
        self._session_open = False

    @staticmethod
    def basicErrorCallback(exception):
        logging.getLogger("kortex_api").error("router error: %s", exception)

    def _call(self, method: str, payload, options, device_id: int = 0):
        import fake_gen3

        if not isinstance(options, RouterClientSendOptions):
            raise TypeError(f"options must be RouterClientSendOptions, got {type(options).__name__}")
        arm = self.transport._arm
        if arm is None:
            from kortex_api.Exceptions.KClientException import KClientException

            raise KClientException(f"{method}: transport is not connected")
        self.transport.send(fake_gen3.WireFrame(method, payload))
        return arm.handle(self, method, payload, options, device_id)
