"""``mqtt://HOST:PORT/TOPIC``: samples from an MQTT broker (paho-mqtt 2.x, VERSION2 callbacks).

A payload is CSV rows in ``--frame`` order (one or several lines) or JSON: an object keyed by
channel, or a list of them. The subscription is made in ``on_connect``, so paho's automatic
reconnection restores it after a broker restart; the session is persistent (clean_session
False) so that QoS 1 messages sent while disconnected are delivered after it. ``publish``
sends an alarm event back to the broker.
"""

from __future__ import annotations

import os

import paho.mqtt.client as mqtt

from ..errors import UsageError
from .sources import Source


class MqttSource(Source):
    def __init__(self, spec, sink, layout, qos: int = 0):
        super().__init__(spec, sink, layout)
        if layout is None:
            raise UsageError("mqtt:// payloads carry no header: declare the columns with --frame \"time[s],position[m],...\"")
        self.qos = qos
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"pneudiag-watch-{os.getpid()}",
                                  clean_session=False)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(min_delay=1, max_delay=8)
        self.connected_once = False
        self._published = []

    def _on_connect(self, client, userdata, flags, reason_code, properties):
        if reason_code.is_failure:
            self.sink.info(f"broker refused the connection: {reason_code}")
            return
        client.subscribe(self.spec.topic, qos=self.qos)
        self.sink.info(("reconnected to" if self.connected_once else "subscribed to") + f" {self.spec.text}")
        self.connected_once = True

    def _on_disconnect(self, client, userdata, flags, reason_code, properties):
        if not self.stop.is_set():
            self.sink.info(f"lost the broker ({reason_code}); reconnecting")

    def _on_message(self, client, userdata, msg):
        text = msg.payload.decode("utf-8", "replace").strip()
        if text.startswith(("{", "[")):
            rows, bad = self.layout.parse_json(text)
            if bad:
                self.sink.malformed(bad)
                return
        else:
            rows, bads = self.layout.parse_csv_lines(text.splitlines())
            for bad in bads:
                self.sink.malformed(bad)
        self.sink.rows(rows)

    def publish(self, topic: str, payload: str, qos: int) -> None:
        self._published.append(self.client.publish(topic, payload, qos=qos))

    def serve(self) -> None:
        self.sink.header(self.layout)
        self.client.connect_async(self.spec.host, self.spec.port, keepalive=10)
        self.client.loop_start()

    def close(self) -> None:
        """After the last event: let the alarms published go out (a few seconds at most), then leave."""
        for info in self._published:
            try:
                info.wait_for_publish(timeout=5.0)
            except (RuntimeError, ValueError):
                pass
        self.client.disconnect()
        self.client.loop_stop()
