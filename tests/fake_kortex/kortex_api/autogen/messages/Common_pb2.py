from fakepb import define_enum, message

define_enum(globals(), "ArmState", {
    "ARMSTATE_UNSPECIFIED": 0, "ARMSTATE_BASE_INITIALIZATION": 1, "ARMSTATE_IDLE": 2,
    "ARMSTATE_INITIALIZATION": 3, "ARMSTATE_IN_FAULT": 4, "ARMSTATE_MAINTENANCE": 5,
    "ARMSTATE_SERVOING_LOW_LEVEL": 6, "ARMSTATE_SERVOING_READY": 7, "ARMSTATE_SERVOING_PLAYING_SEQUENCE": 8,
    "ARMSTATE_SERVOING_MANUALLY_CONTROLLED": 9, "ARMSTATE_BRAKE_RELEASING": 10, "ARMSTATE_RESERVED": 255})
define_enum(globals(), "NotificationType", {
    "NOTIFICATION_TYPE_UNSPECIFIED": 0, "NOTIFICATION_TYPE_THRESHOLD": 1, "NOTIFICATION_TYPE_FIX_RATE": 2,
    "NOTIFICATION_TYPE_EVENT": 3})
define_enum(globals(), "DeviceTypes", {
    "UNSPECIFIED_DEVICE_TYPE": 0, "BASE": 1, "VISION": 2, "BIG_ACTUATOR": 3, "SMALL_ACTUATOR": 4,
    "INTERCONNECT": 5, "GRIPPER": 6, "MEDIUM_ACTUATOR": 7, "XBIG_ACTUATOR": 8})

Empty = message("Empty", {})
Timestamp = message("Timestamp", {"sec": "int", "usec": "int"})
NotificationOptions = message("NotificationOptions", {"type": "int", "rate_m_sec": "int", "threshold_value": "float"})
NotificationHandle = message("NotificationHandle", {"identifier": "int"})
UserProfileHandle = message("UserProfileHandle", {"identifier": "int", "permission": "int"})
Connection = message("Connection", {"user_handle": UserProfileHandle, "connection_information": "str",
                                    "connection_identifier": "int"})
