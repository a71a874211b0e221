"""The MCAP message log: every transport sample the backend received (`runtime backend
--mcap LOG`), for replays (`--replay LOG`) and post-mortems."""
from __future__ import annotations

from pathlib import Path


class McapMessageLog:
    """The raw transport samples the backend received, to an MCAP file (the `mcap` package):
    one channel per key, message encodings `edgemap.frame_packet.v1` and
    `edgemap.segment_packet.v1` (layouts in runtime/transport.py), no schema; log time = receive
    time. Malformed samples are kept too: the log is for replays and post-mortems."""

    def __init__(self, path: str | Path):
        try:
            from mcap.writer import Writer
        except ImportError:
            raise RuntimeError("writing an MCAP message log needs the 'mcap' package (pip install mcap)") from None
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f)
        self._w.start(profile="", library="edgemap")
        self._channels: dict[str, int] = {}

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        if key not in self._channels:
            enc = "edgemap.segment_packet.v1" if key.endswith("/segments") else "edgemap.frame_packet.v1"
            self._channels[key] = self._w.register_channel(key, enc, 0)
        self._w.add_message(self._channels[key], t_ns, bytes(payload), t_ns)

    def close(self) -> None:
        if not self._f.closed:
            self._w.finish()
            self._f.close()


def read_mcap_messages(path: str | Path):
    """Yield (key, payload bytes, log time ns) from an MCAP message log, in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            yield channel.topic, message.data, message.log_time
