from kortex_api.Exceptions.KException import KException
from kortex_api.autogen.messages import Errors_pb2, Frame_pb2


class KServerException(KException):
    """The arm answered with an error. Built as the real one is, from the answer's frame: its payload is an
    Errors `Error` (error code, sub-code, text)."""

    def __init__(self, frame):
        self.frame = frame
        self.error = Frame_pb2.Error()
        try:
            self.error.ParseFromString(frame.payload)
        except Exception:
            self.error.error_code = Errors_pb2.ERROR_INTERNAL
            self.error.error_sub_code = Errors_pb2.FRAME_DECODING_ERR
            self.error.error_sub_string = "Non-parsable payload received from device."
        self.error_code = self.error.error_code
        self.error_sub_code = self.error.error_sub_code
        super().__init__(self.error.error_sub_string)

    def __str__(self):
        return (f"Server error name={Errors_pb2.ErrorCodes.Name(self.error.error_code)}, sub name="
                f"{Errors_pb2.SubErrorCodes.Name(self.error.error_sub_code)} => {self.description} \n")

    def get_error_code(self) -> int:
        return self.error_code

    def get_error_sub_code(self) -> int:
        return self.error_sub_code
