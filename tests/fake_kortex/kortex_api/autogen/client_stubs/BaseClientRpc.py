from kortex_api import RouterClient
from kortex_api.autogen.messages import Base_pb2, Common_pb2


def _expect(value, cls):
    if not isinstance(value, cls):
        raise TypeError(f"expected {cls.__name__}, got {type(value).__name__}")


class BaseClient:
    def __init__(self, router):
        self.router = router

    def GetActuatorCount(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetActuatorCount", None, options, deviceId)

    def SetServoingMode(self, servoingmodeinformation, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        _expect(servoingmodeinformation, Base_pb2.ServoingModeInformation)
        return self.router._call("SetServoingMode", servoingmodeinformation, options, deviceId)

    def GetServoingMode(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetServoingMode", None, options, deviceId)

    def GetArmState(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetArmState", None, options, deviceId)

    def GetProductConfiguration(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetProductConfiguration", None, options, deviceId)

    def SendJointSpeedsCommand(self, jointspeeds, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        _expect(jointspeeds, Base_pb2.JointSpeeds)
        return self.router._call("SendJointSpeedsCommand", jointspeeds, options, deviceId)

    def SendGripperCommand(self, grippercommand, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        _expect(grippercommand, Base_pb2.GripperCommand)
        return self.router._call("SendGripperCommand", grippercommand, options, deviceId)

    def Stop(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("Stop", None, options, deviceId)

    def ApplyEmergencyStop(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("ApplyEmergencyStop", None, options, deviceId)

    def ClearFaults(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("ClearFaults", None, options, deviceId)

    def PlayPreComputedJointTrajectory(self, precomputedjointtrajectory, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        _expect(precomputedjointtrajectory, Base_pb2.PreComputedJointTrajectory)
        return self.router._call("PlayPreComputedJointTrajectory", precomputedjointtrajectory, options, deviceId)

    def GetTrajectoryErrorReport(self, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        return self.router._call("GetTrajectoryErrorReport", None, options, deviceId)

    def Unsubscribe(self, notificationhandle, deviceId=0, options=RouterClient.RouterClientSendOptions()):
        _expect(notificationhandle, Common_pb2.NotificationHandle)
        return self.router._call("Unsubscribe", notificationhandle, options, deviceId)

    def OnNotificationActionTopic(self, callback, notificationoptions, deviceId=0,
                                  options=RouterClient.RouterClientSendOptions()):
        _expect(notificationoptions, Common_pb2.NotificationOptions)
        if not callable(callback):
            raise TypeError("callback must be callable")
        return self.router._call("OnNotificationActionTopic", (callback, notificationoptions), options, deviceId)
