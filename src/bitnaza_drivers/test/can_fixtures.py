"""Shared helpers of the CAN tests: a leak check of python-can buses and reader threads."""
import itertools
import threading
import time
import weakref

import can
import pytest

_channels = itertools.count()


def unique_channel(prefix: str = 'legs') -> str:
    """Return a virtual channel name of this test's own."""
    return f'{prefix}-{next(_channels)}-{time.monotonic_ns()}'


@pytest.fixture
def no_leaked_buses(monkeypatch):
    """Fail the test if a python-can bus it opened is left open or a CAN thread survives."""
    opened = []
    original = can.BusABC.__init__

    def tracking_init(self, *args, **kwargs):
        opened.append(weakref.ref(self))
        original(self, *args, **kwargs)

    monkeypatch.setattr(can.BusABC, '__init__', tracking_init)
    yield opened
    leaked = [ref() for ref in opened
              if ref() is not None and not getattr(ref(), '_is_shutdown', True)]
    deadline = time.monotonic() + 2.0
    names = ('can-rx-', 'leg-can-emulator')
    while time.monotonic() < deadline:
        threads = [t.name for t in threading.enumerate() if t.name.startswith(names)]
        if not threads:
            break
        time.sleep(0.02)
    for bus in leaked:
        bus.shutdown()
    assert not leaked, f'buses left open: {leaked}'
    assert not threads, f'CAN threads still running: {threads}'
