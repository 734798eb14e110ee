class UDPTransport:
    """Datagrams: `send` writes one frame, whole; frames sent from two threads do not mix
    (the simulated arm checks interleaving on the TCP stream only)."""

    _kind = "udp"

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
