from fakepb import define_enum, message

from kortex_api.autogen.messages import Common_pb2

define_enum(globals(), "ActionEvent", {
    "UNSPECIFIED_ACTION_EVENT": 0, "ACTION_END": 1, "ACTION_ABORT": 2, "ACTION_PAUSE": 3, "ACTION_START": 4,
    "ACTION_PREPROCESS_START": 5, "ACTION_PREPROCESS_ABORT": 6, "ACTION_PREPROCESS_END": 7,
    "ACTION_POSTPROCESS_START": 8, "ACTION_POSTPROCESS_ABORT": 9, "ACTION_POSTPROCESS_END": 10,
    "ACTION_FEEDBACK": 11})
define_enum(globals(), "ActionType", {
    "UNSPECIFIED_ACTION": 0, "SEND_TWIST_COMMAND": 1, "SEND_WRENCH_COMMAND": 2, "SEND_JOINT_SPEEDS": 4,
    "REACH_POSE": 6, "REACH_JOINT_ANGLES": 7, "TOGGLE_ADMITTANCE_MODE": 13, "SNAPSHOT": 14,
    "SWITCH_CONTROL_MAPPING": 16, "NAVIGATE_JOINTS": 17, "NAVIGATE_MAPPINGS": 18, "CHANGE_TWIST": 22,
    "CHANGE_JOINT_SPEEDS": 23, "CHANGE_WRENCH": 25, "APPLY_EMERGENCY_STOP": 28, "CLEAR_FAULTS": 29,
    "TIME_DELAY": 31, "EXECUTE_ACTION": 32, "SEND_GRIPPER_COMMAND": 33, "SEND_GPIO_COMMAND": 34,
    "STOP_ACTION": 35, "PLAY_PRE_COMPUTED_TRAJECTORY": 39, "EXECUTE_SEQUENCE": 40,
    "EXECUTE_WAYPOINT_LIST": 41})
define_enum(globals(), "ServoingMode", {
    "UNSPECIFIED_SERVOING_MODE": 0, "SINGLE_LEVEL_SERVOING": 2, "LOW_LEVEL_SERVOING": 3, "BYPASS_SERVOING": 4})
define_enum(globals(), "GripperMode", {
    "UNSPECIFIED_GRIPPER_MODE": 0, "GRIPPER_FORCE": 1, "GRIPPER_SPEED": 2, "GRIPPER_POSITION": 3})
define_enum(globals(), "TrajectoryContinuityMode", {
    "TRAJECTORY_CONTINUITY_MODE_UNSPECIFIED": 0, "TRAJECTORY_CONTINUITY_MODE_POSITION": 1,
    "TRAJECTORY_CONTINUITY_MODE_SPEED": 2, "TRAJECTORY_CONTINUITY_MODE_ACCELERATION": 3})
define_enum(globals(), "TrajectoryErrorType", {
    "TRAJECTORY_ERROR_TYPE_UNSPECIFIED": 0, "TRAJECTORY_ERROR_TYPE_OUTSIDE_WORKSPACE": 1,
    "TRAJECTORY_ERROR_TYPE_ACTUATOR_COUNT_MISMATCH": 2, "TRAJECTORY_ERROR_TYPE_INVALID_DURATION": 3,
    "TRAJECTORY_ERROR_TYPE_JOINT_NO_MOTION": 4, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_SPEED": 5,
    "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_ACCELERATION": 7, "TRAJECTORY_ERROR_TYPE_INVALID_TIME_STEP": 8,
    "TRAJECTORY_ERROR_TYPE_INVALID_TRAJECTORY_SIZE": 9, "TRAJECTORY_ERROR_TYPE_INVALID_JOINT_POSITION": 11,
    "TRAJECTORY_ERROR_TYPE_TRAJECTORY_ALREADY_RUNNING": 15})
define_enum(globals(), "SafetyIdentifier", {
    "UNSPECIFIED_BASE_SAFETY_IDENTIFIER": 0, "FIRMWARE_UPDATE_FAILURE": 1, "EXTERNAL_COMMUNICATION_ERROR": 2,
    "MAXIMUM_AMBIENT_TEMPERATURE": 4, "MAXIMUM_CORE_TEMPERATURE": 8, "JOINT_FAULT": 16,
    "CYCLIC_DATA_JITTER": 32, "REACHED_MAXIMUM_EVENT_LOGS": 64, "NO_KINEMATICS_SUPPORT": 128,
    "BRAKE_REMOVAL_FAILURE": 256, "NETWORK_ERROR": 512, "UNABLE_TO_REACH_POSE": 1024,
    "JOINT_DETECTION_ERROR": 2048, "NETWORK_INITIALIZATION_ERROR": 4096, "MAXIMUM_CURRENT": 8192,
    "MAXIMUM_VOLTAGE": 16384, "MINIMUM_VOLTAGE": 32768, "EMERGENCY_STOP_ACTIVATED": 8388608,
    "EMERGENCY_LINE_ACTIVATED": 16777216, "INRUSH_CURRENT_LIMITER_FAULT": 33554432,
    "NVRAM_CORRUPTED": 67108864, "INCOMPATIBLE_FIRMWARE_VERSION": 134217728,
    "POWERON_SELF_TEST_FAILURE": 268435456, "DISCRETE_INPUT_STUCK_ACTIVE": 536870912,
    "ARM_INTO_ILLEGAL_POSITION": 1073741824})

ServoingModeInformation = message("ServoingModeInformation", {"servoing_mode": "int"})
ActuatorInformation = message("ActuatorInformation", {"count": "int"})
ArmStateInformation = message("ArmStateInformation", {"active_state": "int", "connection": Common_pb2.Connection})
JointSpeed = message("JointSpeed", {"joint_identifier": "int", "value": "float", "duration": "int"})
JointSpeeds = message("JointSpeeds", {"joint_speeds": ("repeated", JointSpeed), "duration": "int"})
Finger = message("Finger", {"finger_identifier": "int", "value": "float"})
Gripper = message("Gripper", {"finger": ("repeated", Finger)})
GripperCommand = message("GripperCommand", {"mode": "int", "gripper": Gripper, "duration": "int"})
GripperRequest = message("GripperRequest", {"mode": "int"})
PreComputedJointTrajectoryElement = message("PreComputedJointTrajectoryElement", {
    "joint_angles": ("repeated", "float"), "joint_speeds": ("repeated", "float"),
    "joint_accelerations": ("repeated", "float"), "time_from_start": "float"})
PreComputedJointTrajectory = message("PreComputedJointTrajectory", {
    "mode": "int", "trajectory_elements": ("repeated", PreComputedJointTrajectoryElement)})
ActionHandle = message("ActionHandle", {"identifier": "int", "action_type": "int", "permission": "int"})
ActionNotification = message("ActionNotification", {
    "action_event": "int", "handle": ActionHandle, "timestamp": Common_pb2.Timestamp,
    "user_handle": Common_pb2.UserProfileHandle, "abort_details": "int", "connection": Common_pb2.Connection})
TrajectoryErrorElement = message("TrajectoryErrorElement", {
    "error_type": "int", "error_identifier": "int", "error_value": "float", "min_value": "float",
    "max_value": "float", "index": "int", "message": "str", "waypoint_index": "int"})
TrajectoryErrorReport = message("TrajectoryErrorReport", {
    "trajectory_error_elements": ("repeated", TrajectoryErrorElement)})
