from fakepb import message

FirmwareVersion = message("FirmwareVersion", {"firmware_version": "int"})
