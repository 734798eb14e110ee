from kortex_api import RouterClient


class DeviceConfigClient:
    def __init__(self, router):
        self.router = router

    def GetFirmwareVersion(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetFirmwareVersion", None, options, deviceId)
