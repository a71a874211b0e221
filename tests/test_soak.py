"""The soak benchmark's machinery on a small run: sensor processes and a backend process over
zenoh, every bad packet counted where it belongs, memory sampled."""
from evaluation.bench_soak import run


def test_soak_counts_every_bad_packet_where_it_belongs():
    f = run(sensors=3, rate=10.0, garbage=0.2, seconds=4.0, objects=2, processes=1, seed=0)
    s, b = f["sent"], f["backend"]
    assert s["garbage"] > 0 and s["valid"] > 0
    assert b["samples"] == s["valid"] + s["garbage"] + 3  # and one end of stream per sensor
    assert b["malformed_packets"] == s["random bytes"] + s["flipped byte"]
    assert b["malformed_messages"] == 4 * s["garbage messages"]
    assert b["key_mismatch"] == s["spoofed header"]
    assert b["sync_outlier"] >= s["future stamp"] and b["inbox_full"] == 0
    assert f["rss_end_mib"] > 0 and f["packets_per_s"] > 0
