"""The pack and verify pool's workers: a SIGTERM handler the parent process has (a library's
crash reporter, say) is not theirs, so closing the pool ends them quietly."""

from __future__ import annotations

import signal

from msapr.manifests.workers import WorkerPool


def _handler_name(_: int) -> str:
    return str(signal.getsignal(signal.SIGTERM))


def test_workers_end_on_sigterm_by_default_whatever_the_parent_installed():
    def noisy(signum, frame):  # pragma: no cover - never called here
        raise SystemExit(99)

    before = signal.signal(signal.SIGTERM, noisy)
    try:
        with WorkerPool(2) as pool:
            seen = set(pool.imap(_handler_name, range(4), 4))
    finally:
        signal.signal(signal.SIGTERM, before)
    assert seen == {str(signal.SIG_DFL)}
