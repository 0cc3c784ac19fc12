"""Serve a log over OPC UA (asyncua's server): one array-valued node whose value is the next
block of whole frames in --frame order, written every block of samples.

    python benchmarks/send_opcua.py sample_logs/valve_null_shift.csv --port 4840 [--rate 1000] [--block 100]

It prints the node and the --frame to give `pneudiag watch opc.tcp://127.0.0.1:4840/NODE --frame ...`,
and waits --wait seconds for the watcher to subscribe before it starts.
"""

import argparse
import asyncio

from _replay import load_frames, paced

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("log")
p.add_argument("--port", type=int, default=4840)
p.add_argument("--rate", type=float, default=1000.0)
p.add_argument("--block", type=int, default=100, help="samples per node value")
p.add_argument("--wait", type=float, default=5.0)
a = p.parse_args()
labels, rows, meta = load_frames(a.log)


async def main():
    from asyncua import Server, ua

    server = Server()
    await server.init()
    server.set_endpoint(f"opc.tcp://127.0.0.1:{a.port}/")
    idx = await server.register_namespace("pneudiag-send")
    obj = await server.nodes.objects.add_object(idx, "rig")
    node = await obj.add_variable(ua.NodeId("rig.block", idx), "block", ua.Variant([float("nan")] * 0, ua.VariantType.Double))
    print("node", node.nodeid.to_string(), "--frame", ",".join(labels), flush=True)
    async with server:
        await asyncio.sleep(a.wait)
        for block in paced(rows, a.rate, a.block):
            await node.write_value(ua.Variant(block.ravel().tolist(), ua.VariantType.Double))
            await asyncio.sleep(0)
        await asyncio.sleep(2.0)


asyncio.run(main())
