"""What the training command lines share (rl_veteranad.cli): stopping at a safe point on Ctrl-C or SIGTERM."""

from __future__ import annotations

import signal

import pytest

from rl_veteranad.cli import StopRequest


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_ctrl_c_and_sigterm_request_a_stop_with_the_shells_exit_code(signum, code, capsys):
    before = {s: signal.getsignal(s) for s in StopRequest.SIGNALS}
    with StopRequest() as stop:
        assert not stop.requested
        signal.raise_signal(signum)
        assert stop.requested and stop.exit_code == code
        with pytest.raises(KeyboardInterrupt):  # a second one gives up on saving
            signal.raise_signal(signum)
    assert {s: signal.getsignal(s) for s in StopRequest.SIGNALS} == before  # both handlers put back
    assert f"{signal.Signals(signum).name}: saving last.pt at the next safe point" in capsys.readouterr().out
