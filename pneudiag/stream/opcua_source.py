"""``opc.tcp://HOST:PORT/NODE[,NODE...]``: blocks of samples from OPC UA array-valued nodes
(asyncua, the optional extra ``pneudiag[opcua]``).

- one node: each value is a flat array of whole frames in ``--frame`` order (as a UDP
  datagram's frames), k x width numbers;
- one node per ``--frame`` column: each value is that column's block; a block of rows is
  taken when every node has a new array of the same length.

The client subscribes to data changes (publishing interval ``PUBLISH_MS``) and, when the
server goes away, connects again with back-off (0.5 s doubling to 8 s) and subscribes anew.
"""

from __future__ import annotations

import asyncio

import numpy as np

from ..errors import UsageError
from .sources import Source

PUBLISH_MS = 10
QUEUE_SIZE = 1000


class OpcuaSource(Source):
    def __init__(self, spec, sink, layout):
        super().__init__(spec, sink, layout)
        try:
            import asyncua  # noqa: F401
        except ImportError:
            raise UsageError("opc.tcp:// needs asyncua: pip install 'pneudiag[opcua]'") from None
        if layout is None:
            raise UsageError("opc.tcp:// carries no header: declare the columns with --frame \"time[s],position[m],...\"")
        n = len(spec.nodes)
        if n not in (1, layout.width):
            raise UsageError(f"{spec.text}: give one node (whole frames) or one per --frame column ({layout.width}), not {n}")
        self._pending: dict[int, np.ndarray] = {}

    def _block(self, index: int, value) -> None:
        arr = np.asarray(value, dtype=float).ravel()
        if len(self.spec.nodes) == 1:
            w = self.layout.width
            if len(arr) == 0 or len(arr) % w:
                self.sink.malformed(f"node value of {len(arr)} numbers is not whole frames of {w}")
                return
            self.sink.rows(arr.reshape(-1, w))
            return
        self._pending[index] = arr
        if len(self._pending) == self.layout.width:
            cols = [self._pending[i] for i in range(self.layout.width)]
            self._pending = {}
            if len({len(c) for c in cols}) != 1:
                self.sink.malformed("the nodes' blocks differ in length: " + ",".join(str(len(c)) for c in cols))
                return
            self.sink.rows(np.column_stack(cols))

    def serve(self) -> None:
        self.sink.header(self.layout)
        asyncio.run(self._main())

    async def _main(self) -> None:
        from asyncua import Client

        url = f"opc.tcp://{self.spec.host}:{self.spec.port}"
        source = self

        class Handler:
            def __init__(self, ids):
                self.ids = ids

            def datachange_notification(self, node, val, data):
                source._block(self.ids[node.nodeid.to_string()], val)

        delay = 0.5
        first = True
        while not self.stop.is_set():
            client = Client(url=url, timeout=4)
            try:
                await client.connect()
            except (OSError, asyncio.TimeoutError, Exception) as exc:  # noqa: B014 - any failure to connect is retried
                self.sink.info(f"cannot connect to {url} ({type(exc).__name__}); retrying in {delay:g} s")
                await asyncio.sleep(delay)
                delay = min(delay * 2, 8.0)
                continue
            delay = 0.5
            try:
                nodes = [client.get_node(n) for n in self.spec.nodes]
                handler = Handler({nd.nodeid.to_string(): i for i, nd in enumerate(nodes)})
                sub = await client.create_subscription(PUBLISH_MS, handler)
                await sub.subscribe_data_change(nodes, queuesize=QUEUE_SIZE)  # blocks written faster than published are kept
                self.sink.info(("subscribed to" if first else "subscribed again to") + f" {self.spec.text}")
                first = False
                while not self.stop.is_set():
                    await asyncio.sleep(0.2)
                    await client.check_connection()
            except Exception as exc:  # the server went away: connect again
                if not self.stop.is_set():
                    self.sink.info(f"lost {url} ({type(exc).__name__}); reconnecting")
            finally:
                try:
                    await client.disconnect()
                except Exception:
                    pass
