from kortex_api.Exceptions.KException import KException


class KServerException(KException):
    """The arm answered with an error: an error code and a sub-code (Errors_pb2)."""

    def __init__(self, error_code: int, sub_code: int, description: str = ""):
        from kortex_api.autogen.messages import Errors_pb2

        self._code, self._sub = int(error_code), int(sub_code)
        super().__init__(f"Server error name={Errors_pb2.ErrorCodes.Name(self._code)}, sub name="
                         f"{Errors_pb2.SubErrorCodes.Name(self._sub)} => {description}")

    def get_error_code(self) -> int:
        return self._code

    def get_error_sub_code(self) -> int:
        return self._sub
