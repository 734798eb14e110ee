from kortex_api import RouterClient
from kortex_api.autogen.messages import Session_pb2


class SessionManager:
    def __init__(self, router):
        self.router = router

    def CreateSession(self, createSessionInfo, options=RouterClient.RouterClientSendOptions()):
        if not isinstance(createSessionInfo, Session_pb2.CreateSessionInfo):
            raise TypeError("CreateSession takes a Session_pb2.CreateSessionInfo")
        return self.router._call("CreateSession", createSessionInfo, options)

    def CloseSession(self, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("CloseSession", None, options)
