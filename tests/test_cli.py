"""What the command lines share (rl_veteranad.cli): stopping at a safe point on Ctrl-C or SIGTERM, and a refused
write as one message and exit code."""

from __future__ import annotations

import errno
import signal

import pytest

from rl_veteranad.cli import StopRequest, exits_on_failed_write
from rl_veteranad.common.files import WRITE_FAILED, WriteError


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_request_a_stop_with_the_shells_exit_code(signum, code, capsys, monkeypatch):
    before = {s: signal.getsignal(s) for s in StopRequest.SIGNALS}
    with StopRequest(saving="the finished episodes") as stop:
        assert not stop.requested
        signal.raise_signal(signum)
        assert stop.requested and stop.exit_code == code
        signal.raise_signal(signum)  # the same signal at once: forwarded by a parent that got it too, one request
        assert stop.requested and stop.exit_code == code
        monkeypatch.setattr(StopRequest, "REPEAT_S", 0.0)
        with pytest.raises(KeyboardInterrupt):  # a second one later gives up on saving
            signal.raise_signal(signum)
    assert {s: signal.getsignal(s) for s in StopRequest.SIGNALS} == before  # both handlers put back
    assert (f"{signal.Signals(signum).name}: saving the finished episodes at the next safe point"
            in capsys.readouterr().out)


def test_another_signal_after_a_stop_request_aborts_at_once():
    with StopRequest() as stop:
        signal.raise_signal(signal.SIGTERM)
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert stop.exit_code == 143


@pytest.mark.parametrize("error, message", [
    (WriteError("cannot write runs/x/last.pt: No space left on device (ENOSPC); the previous last.pt, if any, "
                "is intact"), "error: cannot write runs/x/last.pt: No space left on device (ENOSPC)"),
    # a library's own file (the CSV logger's) refused by the disk: the same message, made from the OSError
    (OSError(errno.EROFS, "Read-only file system", "runs/x/logs/metrics.csv"),
     "error: cannot write runs/x/logs/metrics.csv: Read-only file system (EROFS); the previous metrics.csv, if "
     "any, is intact. Free disk space or make runs/x/logs writable, then run the command again"),
])
def test_a_refused_write_is_one_message_and_exit_code_74(error, message, capsys):
    @exits_on_failed_write
    def main():
        raise error

    assert main() == WRITE_FAILED == 74
    assert message in capsys.readouterr().err


def test_other_os_errors_are_not_taken_for_a_refused_write():
    @exits_on_failed_write
    def main():
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "data/missing")

    with pytest.raises(FileNotFoundError):
        main()
