from kortex_api import RouterClient


class BaseCyclicClient:
    def __init__(self, router):
        self.router = router

    def RefreshFeedback(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("RefreshFeedback", None, options, deviceId)
