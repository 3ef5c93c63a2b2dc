"""Front ends over the host: the interactive console and the Marlin-style serial port."""
