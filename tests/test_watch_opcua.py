"""`watch opc.tcp://`: asyncua's own server (on a free loopback port, in this process)
publishes blocks of samples in an array-valued node; the watcher receives every block."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np
import pytest

asyncua = pytest.importorskip("asyncua", reason="the pneudiag[opcua] extra (in the test extra)")

from pneudiag.engine.rules import load_rules  # noqa: E402
from pneudiag.model.params import Rig  # noqa: E402
from pneudiag.stream.frames import parse_frame_option  # noqa: E402
from pneudiag.stream.runner import Collecting  # noqa: E402
from pneudiag.stream.session import Session  # noqa: E402
from pneudiag.stream.sources import Sink, parse_source  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def block(k0, n):
    t = (k0 + np.arange(n)) * 1e-3
    return np.column_stack([t, 100.0 + t]).ravel()  # whole frames: time[s], position[mm]


class OpcServer(threading.Thread):
    """asyncua's server writing BLOCKS blocks of 100 samples, one every 50 ms, after a first one."""

    BLOCKS = 20

    def __init__(self, port):
        super().__init__(daemon=True)
        self.port = port
        self.ready = threading.Event()
        self.go = threading.Event()
        self.done = threading.Event()

    def run(self):
        asyncio.run(self._main())

    async def _main(self):
        from asyncua import Server, ua

        server = Server()
        await server.init()
        server.set_endpoint(f"opc.tcp://127.0.0.1:{self.port}/")
        idx = await server.register_namespace("pneudiag-test")
        obj = await server.nodes.objects.add_object(idx, "rig")
        node = await obj.add_variable(ua.NodeId("rig.block", idx), "block",
                                      ua.Variant(block(0, 100).tolist(), ua.VariantType.Double))
        self.nodeid = node.nodeid.to_string()
        async with server:
            self.ready.set()
            while not self.go.is_set():
                await asyncio.sleep(0.05)
            for b in range(1, self.BLOCKS):
                await node.write_value(ua.Variant(block(100 * b, 100).tolist(), ua.VariantType.Double))
                await asyncio.sleep(0.05)
            self.done.set()
            await asyncio.sleep(3.0)


def test_blocks_from_an_array_node_arrive_as_rows():
    port = free_port()
    srv = OpcServer(port)
    srv.start()
    assert srv.ready.wait(30)
    layout = parse_frame_option("time[s],position[mm]", {"actuator": "axis-1"})
    spec = parse_source(f"opc.tcp://127.0.0.1:{port}/{srv.nodeid}")
    from pneudiag.stream.opcua_source import OpcuaSource

    sink = Sink()
    src = OpcuaSource(spec, sink, layout)
    session = Session({None: Rig()}, load_rules(), spec.text)
    runner = Collecting(session, sink, src, stale_after=60.0, exit_after_idle=None)
    th = threading.Thread(target=runner._loop, daemon=True)
    src.start()
    th.start()
    deadline = time.time() + 30
    while time.time() < deadline and not any("subscribed" in m for m in runner.messages):
        time.sleep(0.05)
    assert any("subscribed" in m for m in runner.messages), runner.messages
    srv.go.set()
    assert srv.done.wait(30)
    deadline = time.time() + 10
    while time.time() < deadline and session.count.rows < 100 * OpcServer.BLOCKS:
        time.sleep(0.05)
    assert session.count.rows == 100 * OpcServer.BLOCKS and session.count.malformed == 0
    mon = session.monitors["axis-1"]
    assert mon.out_of_order == 0 and mon.t_last == pytest.approx((100 * OpcServer.BLOCKS - 1) * 1e-3)
    src.stop.set()
    sink.end()
    th.join(10)
