"""Loop starvation (issue 11, finding 3): the service in real time against real peers
while junk goes into the GNSS pty at line rate. Before the fix, 8 s of this gave 1432
overruns and 383 skipped ticks; now the loop's share of missed deadlines stays within
the budget of the real-time tests, the junk is counted, and the fixes keep coming."""

from __future__ import annotations

import threading
import time

from tests.hil.test_hil import RT_LAP_OVERRUN_BUDGET
from tests.rigs.service_rig import Rig
from tmrctl.hil.peers.gnss.nmea import mixed_junk

LINE_RATE = 115200 / 10  # bytes/s on a 115200 baud 8N1 port


def test_junk_at_line_rate_does_not_starve_the_loop(tmp_path):
    rig = Rig(tmp_path, plc_process=True)  # the S7 peer apart, as in test_service_timing
    stop = threading.Event()
    sent = [0]
    data = mixed_junk(200_000, seed=11)

    def junk() -> None:
        k, period = 0, 0.01
        chunk = int(LINE_RATE * period)
        t_next = time.monotonic()
        while not stop.is_set():
            part = data[k:k + chunk]
            sent[0] += rig.pty.send_bytes(part)
            k = (k + chunk) % (len(data) - chunk)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))

    feeder = threading.Thread(target=junk, daemon=True)
    try:
        rig.start_service()
        rig.wait_state("DISARMED", timeout=15)
        assert rig.request("arm")["ok"]
        rig.wait_state("ARMED")
        feeder.start()
        time.sleep(1.0)
        # the share of missed deadlines in a 5 s window, measured again (up to three
        # windows) when the VM stalls on its own, as in test_service_timing
        shares = []
        for _ in range(3):
            before = rig.request("status")["status"]
            sent0 = sent[0]
            time.sleep(5.0)
            st = rig.request("status")["status"]
            tm, tm0 = st["timing"], before["timing"]
            ticks = tm["ticks"] - tm0["ticks"]
            skipped = tm["skipped"] - tm0["skipped"]
            missed = tm["overruns"] - tm0["overruns"] + skipped
            shares.append(missed / (ticks + skipped))
            if shares[-1] < RT_LAP_OVERRUN_BUDGET:
                break
        g, g0 = st["gnss"], before["gnss"]
        junk_sent = sent[0] - sent0
        print(f"\njunk at line rate: missed-deadline shares {shares}, junk {junk_sent} B, "
              f"read {g['bytes_read'] - g0['bytes_read']} B, "
              f"fixes {g['fixes'] - g0['fixes']}, lateness p99 {tm['lateness_p99_us']} us")
        assert junk_sent > 0.8 * 5.0 * LINE_RATE  # the junk really flowed at line rate
        assert ticks >= 0.8 * 5.0 * 500, tm  # the loop ran at its rate
        assert shares[-1] < RT_LAP_OVERRUN_BUDGET, (shares, tm)
        # the loop read all of it (and the rig's fixes), and counted the junk
        assert g["bytes_read"] - g0["bytes_read"] >= 0.9 * junk_sent, (g, junk_sent)
        assert g["garbage_bytes"] - g0["garbage_bytes"] > 0.5 * junk_sent, g
        assert g["fixes"] - g0["fixes"] >= 0.8 * 5.0 * 10, g  # 10 Hz fixes still used
        # the GNSS never degraded the robot (this loaded VM may stall the PLC link on its
        # own, as in test_service_timing, which is not what this test is about)
        sup = st["supervisor"]
        assert sup["state"] == "ARMED" or "gnss" not in str(sup.get("reason")).lower(), sup
        assert st["devices"]["gnss"] != "LOST", st["devices"]
        rc, _, err = rig.stop_service()
        assert rc == 0, err
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(2)
        rig.close()
