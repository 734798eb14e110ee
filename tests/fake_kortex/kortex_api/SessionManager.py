import threading

from kortex_api import RouterClient
from kortex_api.autogen.messages import Session_pb2


class SessionManager:
    """CreateSession, then a keep-alive thread of its own that writes a frame on the router's transport every
    `keepalive_s` of the arm (the real SessionManager keeps the session alive the same way, from its own
    thread), until CloseSession or the transport is gone."""

    def __init__(self, router):
        self.router = router
        self._stop = threading.Event()
        self._thread = None

    def CreateSession(self, createSessionInfo, options=RouterClient.RouterClientSendOptions()):
        if not isinstance(createSessionInfo, Session_pb2.CreateSessionInfo):
            raise TypeError("CreateSession takes a Session_pb2.CreateSessionInfo")
        result = self.router._call("CreateSession", createSessionInfo, options)
        arm = self.router.transport._arm
        if arm is not None and arm.keepalive_s > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._keep_alive, args=(arm.keepalive_s,),
                                            name="fake-kortex-keepalive", daemon=True)
            self._thread.start()
        return result

    def _keep_alive(self, period_s: float):
        import fake_gen3

        while not self._stop.wait(period_s):
            transport = self.router.transport
            if transport._arm is None or not self.router._session_open:
                return
            try:
                transport.send(fake_gen3.WireFrame("KeepAlive", None))
            except Exception:
                pass

    def CloseSession(self, options=RouterClient.RouterClientSendOptions()):
        self._stop.set()
        return self.router._call("CloseSession", None, options)
