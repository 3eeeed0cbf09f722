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


def test_a_pool_closed_at_once_ends_even_when_the_parent_swallows_sigterm():
    """A pool closed right after it started (pack's first input refused) must not reach a
    worker still running the parent's handler: one that records SIGTERM and goes on (what
    `msapr train` holds) would leave `close` waiting for the worker forever."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import signal
        from msapr.manifests.workers import WorkerPool
        signal.signal(signal.SIGTERM, lambda signum, frame: None)
        for _ in range(30):
            with WorkerPool(2):
                pass
        print("closed")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "closed", proc.stderr
