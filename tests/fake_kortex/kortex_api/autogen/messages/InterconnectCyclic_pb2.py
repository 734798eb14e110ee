from fakepb import message

from kortex_api.autogen.messages import GripperCyclic_pb2

Feedback = message("Feedback", {"status_flags": "int", "jitter_comm": "int", "voltage": "float",
                                "temperature_core": "float", "fault_bank_a": "int", "fault_bank_b": "int",
                                "warning_bank_a": "int", "warning_bank_b": "int",
                                "gripper_feedback": GripperCyclic_pb2.Feedback})
