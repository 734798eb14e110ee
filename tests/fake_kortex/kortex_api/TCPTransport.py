class TCPTransport:
    """A byte stream: `send` writes one frame, and two frames written at once from two threads interleave
    (the simulated arm counts that as the corruption it is). It takes no lock of its own, like the real one."""

    _kind = "tcp"

    def __init__(self):
        self._arm = None

    def connect(self, ip: str, port: int):
        import fake_gen3

        arm = fake_gen3.lookup(ip)
        arm.connect(self, port)
        self._arm = arm

    def disconnect(self):
        arm, self._arm = self._arm, None
        if arm is not None:
            arm.disconnect(self)

    def send(self, frame):
        arm = self._arm
        if arm is None:
            from kortex_api.Exceptions.KClientException import KClientException

            raise KClientException("send: transport is not connected")
        arm.transmit(self, frame)
