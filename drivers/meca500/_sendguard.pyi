# The C extension drivers/meca500/_sendguard.c (see its header comment and send_guard.py).

EXPIRED: int
WOULD_BLOCK: int

def send_before(fd: int, data: bytes, deadline_ns: int, /) -> int: ...
