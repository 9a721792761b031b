"""``clarkeflow logger``: the Rerun logger, one package. :mod:`.service` (the process: subscribe,
buffer, send), :mod:`.rows` (the log model: messages -> rows -> columns), :mod:`.geometry` (the 3D
robot), :mod:`.blueprint` (the viewer layout), :mod:`.read` (reading a recording back)."""
