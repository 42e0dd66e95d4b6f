"""Test-session set-up shared by every test folder."""

import signal

# A test run started in the background of a non-interactive shell (``nohup ... &``, some CI
# runners) inherits SIGINT ignored, and every process it starts would too: the Ctrl-C tests
# would see nothing. Python's own handler here, so children exec with the default again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
