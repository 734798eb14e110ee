from fakepb import message

MotorFeedback = message("MotorFeedback", {"motor_id": "int", "position": "float", "velocity": "float",
                                          "current_motor": "float", "voltage": "float",
                                          "temperature_motor": "float"})
Feedback = message("Feedback", {"status_flags": "int", "fault_bank_a": "int", "fault_bank_b": "int",
                                "warning_bank_a": "int", "warning_bank_b": "int",
                                "motor": ("repeated", MotorFeedback)})
