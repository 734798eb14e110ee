class TCPTransport:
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
