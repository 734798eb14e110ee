from fakepb import message

# The router's frame: a header and a serialised payload; an error answer carries an Error as its payload.
Header = message("Header", {"frame_info": "int", "header_version": "int", "message_info": "int",
                            "service_info": "int", "payload_length": "int", "session_id": "int"})
Error = message("Error", {"error_code": "int", "error_sub_code": "int", "error_sub_string": "str"})
Frame = message("Frame", {"header": Header, "payload": "bytes"})
