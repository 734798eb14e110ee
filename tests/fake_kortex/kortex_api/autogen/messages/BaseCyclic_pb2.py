from fakepb import message

from kortex_api.autogen.messages import InterconnectCyclic_pb2

ActuatorFeedback = message("ActuatorFeedback", {
    "command_id": "int", "status_flags": "int", "jitter_comm": "int", "position": "float", "velocity": "float",
    "torque": "float", "current_motor": "float", "voltage": "float", "temperature_motor": "float",
    "temperature_core": "float", "fault_bank_a": "int", "fault_bank_b": "int", "warning_bank_a": "int",
    "warning_bank_b": "int"})
BaseFeedback = message("BaseFeedback", {
    "active_state_connection_identifier": "int", "active_state": "int", "arm_voltage": "float",
    "arm_current": "float", "temperature_cpu": "float", "temperature_ambient": "float",
    "tool_pose_x": "float", "tool_pose_y": "float", "tool_pose_z": "float", "tool_pose_theta_x": "float",
    "tool_pose_theta_y": "float", "tool_pose_theta_z": "float", "fault_bank_a": "int", "fault_bank_b": "int",
    "warning_bank_a": "int", "warning_bank_b": "int"})
Feedback = message("Feedback", {"frame_id": "int", "base": BaseFeedback, "actuators": ("repeated", ActuatorFeedback),
                                "interconnect": InterconnectCyclic_pb2.Feedback})
