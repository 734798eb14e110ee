from fakepb import message

CreateSessionInfo = message("CreateSessionInfo", {"username": "str", "password": "str",
                                                  "session_inactivity_timeout": "int",
                                                  "connection_inactivity_timeout": "int"})
