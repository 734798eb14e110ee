from fakepb import define_enum, message

define_enum(globals(), "EndEffectorType", {
    "END_EFFECTOR_TYPE_UNSPECIFIED": 0, "END_EFFECTOR_TYPE_NOT_INSTALLED": 1,
    "END_EFFECTOR_TYPE_L31_GRIPPER_2F": 2, "END_EFFECTOR_TYPE_ROBOTIQ_2F_85": 3,
    "END_EFFECTOR_TYPE_ROBOTIQ_2F_140": 4})
define_enum(globals(), "ModelId", {"MODEL_ID_UNSPECIFIED": 0, "MODEL_ID_L53": 1, "MODEL_ID_L31": 2,
                                   "MODEL_ID_HDK": 3})

CompleteProductConfiguration = message("CompleteProductConfiguration", {
    "kin": "str", "model": "int", "assembly_plant": "str", "model_year": "str", "degree_of_freedom": "int",
    "base_type": "int", "end_effector_type": "int", "vision_module_type": "int", "interface_module_type": "int",
    "arm_laterality": "int", "wrist_type": "int", "brake_type": "int"})
