"""RTK corrections end to end on the bench: the service's NTRIP client fetches the bench
caster's RTCM3 into the factory-default receiver it configured; corrections lost and back."""

from __future__ import annotations

import re

from tests.hil.test_hil import demo


def test_lockstep_lap_with_ntrip_corrections_meets_the_rtk_targets(tmp_path):
    m = demo(tmp_path, "a", True, 'sim.gnss_corrections="ntrip"')
    assert not m["diverged"] and m["faults"] == []
    assert m["ss_rms"] <= 0.02 and m["ss_max"] <= 0.05
    assert m["log_dropped"] == 0
    g = m["bench_gnss"]
    assert g["acks"] >= 15 and g["naks"] == 0 and g["rate_ms"] == 100 and g["highprec"]
    assert [q for _t, q in g["quality_log"]][-1] == "fixed"
    c = m["corrections"]
    assert c["frames"] > 100 and c["station"] == 42 and c["corrupt"] == 0
    assert {"1005", "1077", "1097", "1127", "1230"} <= set(c["types"])
    assert g["rtcm_frames"] >= c["frames"] - 10  # what the client passed on arrived


def test_ntrip_down_degrades_decays_and_recovers_without_restart(tmp_path):
    m = demo(tmp_path, "d", True, faults=["ntrip-down@10:8", "rtcm-garbage@2:2"])
    ev = m["events"]
    lost = [e for e in ev if e["reason"].startswith("corrections lost")]
    assert len(lost) == 1 and lost[0]["to"] == "DEGRADED"
    age = float(re.search(r"age ([\d.]+) s", lost[0]["reason"]).group(1))
    assert 5.0 <= age <= 5.0 + 0.002 + 1e-6  # max_correction_age + one tick (3 decimals)
    # the last epoch before the caster stopped left at t = 9 s (1 Hz)
    assert 14.0 <= lost[0]["t"] <= 14.0 + 0.002 + 0.05
    back = [e for e in ev if e["reason"].startswith("corrections back")]
    assert back and back[0]["t"] > 18.0 and back[0]["to"] == "RUNNING"
    assert m["faults"] == [{"t": lost[0]["t"], "state": "DEGRADED",
                            "reason": lost[0]["reason"]}]  # no stop, no restart
    assert sum(e["to"] == "DISARMED" and e["from"] == "STARTING" for e in ev) == 1
    q = m["bench_gnss"]["quality_log"]
    floated = [t for t, s in q if s == "float" and 10.0 < t < 18.0]
    refixed = [t for t, s in q if s == "fixed" and t > 18.0]
    assert floated and abs(floated[0] - 12.0) < 0.2  # rtk_float_after = 3 s after t = 9
    # RTK fixed again once the corrections are back: the receiver's re-convergence
    # (sim.rtk_converge, 5 s) after the service saw them return. In lockstep the client's
    # reconnect back-off runs on the wall clock while the bench runs faster, so when they
    # return in bench time varies; the real-time figure is benchmarks/bench_gnss_rtk.py's
    assert refixed and refixed[0] <= back[0]["t"] + 5.0 + 1.0, (refixed[0], back[0]["t"])
    assert m["outage_tracking"] and m["outage_tracking"][0]["e_max"] is not None
    assert m["log_dropped"] == 0
    # rtcm-garbage: every corrupt frame counted by the client, none reached the receiver
    c, b = m["corrections"], m["bench_gnss"]
    assert b["caster"]["corrupted"] >= 6  # 2 epochs of 3 MSM7
    assert c["corrupt"] == b["caster"]["corrupted"]
    assert b["rtcm_corrupt"] == 0


def test_lap_with_configure_false_on_a_factory_receiver_is_reported(tmp_path):
    m = demo(tmp_path, "f", True, "gnss.configure=false", "sim.duration=8")
    verdict = m["corrections"]["fix_check"]
    assert "1.0 Hz" in verdict and "5-decimal" in verdict
    assert m["bench_gnss"]["acks"] == 0 and m["bench_gnss"]["rate_ms"] == 1000
    log = (tmp_path / "f" / "hil" / "service_stderr.log").read_text()
    assert "ERROR tmrctl.gnss: gnss: receiver misconfigured (gnss.configure = false)" in log
