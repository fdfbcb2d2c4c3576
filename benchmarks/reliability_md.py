"""RELIABILITY.md from the stored results of benchmarks/reliability.py (no measuring here)."""

from __future__ import annotations

from collections import defaultdict

HEAD = """# Reliability

What gcs-ilc was put through, how often, and what held. Every figure below comes from
`python benchmarks/reliability.py PART` (PART = `matrix`, `kill`, `soak`), which stores its raw
results in `benchmarks/results/reliability-PART.json` and rewrites this file; `python
benchmarks/reliability.py render` rewrites it from the stored results alone. Each run is a real
`gcs-ilc` process flying a real `sitl-mock` process over UDP on 127.0.0.1, in lockstep. The
machine is shared with other jobs, so wall times are noisy: compare ratios within one table.
A fast subset runs with the test suite: `tests/reliability/`.
"""


def _fmt_norms(norms):
    return ", ".join(f"{v:.6g}" for v in norms[:3]) + (" ..." if len(norms) > 3 else "")


def _matrix(doc, title: str = "Fault matrix") -> list[str]:
    out = [f"## {title}", "", f"Command: `{doc['command']}`. Machine: {doc['machine']}.", ""]
    if doc.get("note"):
        out += [doc["note"], ""]
    if doc.get("partial"):
        out += [
            "**Cut short**: only the cells below finished on this machine in the time "
            "there was; the rest of the matrix was not run.",
            "",
        ]
    if doc.get("quick"):
        every = "--every-value" in doc.get("command", "")
        out += [
            "A subset (`--quick`: one seed, 3 trials a cell"
            + (", every value of each fault" if every else ", the harder value of each fault")
            + ") of the full matrix (two seeds for the loss cells, 6 trials a cell); the cells "
            "listed are those run so far (`--only` adds cells to the stored results, "
            "`--resume` runs the ones a run cut short did not reach).",
            "",
        ]
    out += [
        "Each cell flies the default mission (251 samples) with the pymavlink backend unless it "
        "says otherwise, against an external `sitl-mock` with the cell's faults (`mock args`): "
        "the upload cells on the `ideal` vehicle (its built-in player; px4 and ardupilot fly "
        "the upload transport through an onboard player that runs in real time, not in "
        "lockstep), the stream cells on the mission's `px4` personality (takeoff first). "
        "*held*: the campaign completed and learned exactly what the loss-free run of the "
        "same transport learned (error norms of the valid trials equal to 1e-6 relative); "
        "*stopped*: it ended with the reason shown (exit 1). *slowdown*: wall time over the "
        "loss-free cell's of the same transport and personality.",
        "",
        "*code*: the commit the cell ran on (`+`: with uncommitted changes to `gcs_ilc/`; "
        "*earlier*: run before cells recorded it), and the machine's 1-min load then.",
        "",
        "| cell | mock args | result | trials flown (invalid) | wall s | slowdown | code (load) "
        "| reason |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cells = doc["cells"]
    base = {}
    for c in cells:
        if "loss-free" in c["fault"]:
            base[(c["transport"], c["fault"].split(":")[0], c.get("backend", "pymavlink"))] = c
    for c in cells:
        ap = c["fault"].split(":")[0] if ":" in c["fault"] else "loss-free"
        ref = base.get((c["transport"], ap, c.get("backend", "pymavlink"))) or base.get(
            (c["transport"], "loss-free", "pymavlink")
        )
        result = "stopped" if c["rc"] else "completed"
        if c["rc"] == 0 and ref and ref.get("norms"):
            a, b = ref["norms"], c.get("norms", [])
            same = len(a) == len(b) and all(
                abs(x - y) <= 1e-6 * max(abs(x), 1e-9) for x, y in zip(a, b, strict=True)
            )
            result = "held" if same else f"completed, learning differs ({_fmt_norms(b)})"
        slow = f"{c['wall_s'] / ref['wall_s']:.1f}x" if ref and ref["wall_s"] else ""
        reason = c["reason"] if c["rc"] else ""
        if not reason and c.get("invalid_reasons"):
            reason = "flown again: " + "; ".join(c["invalid_reasons"])
        reason = reason.replace("|", "/")
        code = c.get("code", "earlier")
        if c.get("load_1min") is not None:
            code += f" ({c['load_1min']:.0f})"
        out.append(
            f"| {c['name']} | `{c['mock_args']}` | {result} | {c.get('flown', 0)} "
            f"({c.get('invalid', 0)}) | {c['wall_s']:.0f} | {slow} | {code} | {reason} |"
        )
    return out + [""]


def _kill(doc) -> list[str]:
    pts = doc["points"]
    held = sum(p["held"] for p in pts)
    by_phase = defaultdict(lambda: [0, 0])
    for p in pts:
        by_phase[p["phase"]][0] += 1
        by_phase[p["phase"]][1] += p["held"]
    out = [
        "## kill -9 at seeded points, then resume",
        "",
        f"Command: `{doc['command']}`. Machine: {doc['machine']}.",
        "",
        f"`gcs-ilc fly tests/data/short.yaml --trials {doc['trials']}` (embedded sitl-mock, "
        "400 rest samples) killed with SIGKILL at seeded points: 1 in 10 at a random time in "
        "the first 3 s of the process (start-up), 4 in 10 at a random time after its first "
        "event (`connecting`) within the uninterrupted run's "
        f"{doc['reference_wall_s']} s from there to the end, half at a random write of a "
        "run-folder file (`benchmarks/crash_child.py`: just before it, half-way through its "
        "temporary file, or just after its rename). Then `gcs-ilc resume` (or, where no run "
        "folder exists yet because the vehicle had not answered, the same `fly` again). "
        "*held*: the recovered run's final learning state equals the uninterrupted run's "
        "(s within 1e-6 deg, norms within 1e-7 relative, same law terms and convergence) and "
        "no file under a committed name is torn or uncommitted.",
        "",
        f"**{held} of {len(pts)} held.**",
        "",
        "| phase at the kill | points | held |",
        "|---|---|---|",
    ]
    for phase, (n, h) in sorted(by_phase.items()):
        out.append(f"| {phase} | {n} | {h} |")
    failed = [p for p in pts if not p["held"]]
    if failed:
        out += ["", "Failures:", ""]
        out += [
            f"- point {p['index']} ({p['kind']}, {p['phase']}): {p.get('detail', '')}"
            for p in failed
        ]
    statuses = defaultdict(int)
    for p in pts:
        statuses[str(p.get("status_after_kill"))] += 1
    out += [
        "",
        "Status a reader saw after the kill (`RunFolder.status`, export's `status`): "
        + ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items()))
        + ".",
    ]
    kept = sum(bool(p.get("set_aside")) for p in pts)
    out += [
        f"Runs where the interrupted trial's files were kept beside the retry "
        f"(`trials/NNNN.interrupted-K.*`): {kept}.",
        "",
    ]
    return out


def _soak(doc) -> list[str]:
    first = (
        "after the first tenth of the trials"
        if "rss_series" in doc
        else "4 s after start (still importing: not a baseline)"
    )
    cut = (
        f" **Cut short** at {doc['trials_done']} of {doc['trials']} trials (SIGINT, exit 1)."
        if doc["trials_done"] < doc["trials"]
        else ""
    )
    return [
        "## Soak",
        "",
        f"Command: `{doc['command']}`. Machine: {doc['machine']}.",
        "",
        f"One lockstep campaign of {doc['trials']} trials of `tests/data/short.yaml` "
        "(61 samples, upload transport, Q-filtered ILC only) with the embedded sitl-mock; "
        f"exit {doc['rc']}, {doc['trials_done']} trials done.{cut} The machine's load rose "
        "during the run, so the per-trial times compare the machine as "
        "much as gcs-ilc.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| wall s per trial, median of the first tenth | {doc['per_trial_first_tenth_s']} |",
        f"| wall s per trial, median of the last tenth | {doc['per_trial_last_tenth_s']} |",
        f"| gcs-ilc resident memory {first} | {doc['rss_first_kb']} kB |",
        f"| gcs-ilc resident memory at the end | {doc['rss_last_kb']} kB |",
        f"| gcs-ilc resident memory, maximum | {doc['rss_max_kb']} kB |",
        f"| run folder | {doc['run_folder_mb']} MB |",
        "",
        "A 1000-trial soak that ran to its end, with per-decile memory and time of both "
        "processes, the MAVSDK backend and a byte-for-byte determinism check, is in "
        'BENCHMARKS.md, "Soak: 1000 lockstep trials" (`python benchmarks/soak.py`). The '
        "MAVSDK backend's slow RSS growth (+1.0 MB per 100 upload trials, +114 kB per 100 "
        "stream trials) is in the library, not in gcs-ilc: under `--tracemalloc` gcs-ilc's "
        "Python heap stayed flat (+64 kB from trial 20 to 100) and malloc's bytes in use too "
        "(-548 kB) while its free heap grew +1.8 MB and RSS +1.5 MB (all anonymous memory), "
        "from native calls that ran per trial only on that backend then (MissionRaw upload "
        "and download, MavlinkDirect.send_message: `benchmarks/mavsdk_memory.py`); the pymavlink "
        "backend, measured the same way, +296 kB from trial 20 to 150 (BENCHMARKS.md). "
        "Since 2026-12-17 a trial leaves no cyclic garbage on either backend (the run files' "
        "indented JSON and MAVSDK's per-datagram ctypes type each left some: "
        "`tests/reliability/test_soak_short.py` counts it); RSS still grows, natively "
        '(BENCHMARKS.md, "Soak", the 22:26 UTC 1000-trial run: +154 kB per 100 trials).',
        "",
        'Since 2026-12-18 the growth is accounted for (BENCHMARKS.md, "Soak", 2026-12-18 '
        "06:49-07:45 and 09:49 UTC). Over 1000 lockstep trials (pymavlink upload) CPU per "
        "trial, file descriptors and threads stay flat, and glibc's main heap keeps one size "
        "after one extension (trial 760 or 1431). "
        "malloc's bytes in use grow by two bounded caches (numpy's small-buffer cache, at "
        "most 3.7 MB a thread, and glibc's tcache, about 240 kB a thread) and the learning "
        "state's own history, 48 B a trial, which `resume` needs "
        "(`test_a_campaign_keeps_per_trial_only_its_learning_history` counts it with "
        "tracemalloc: exactly 48 B a trial, anything else under 16 B). gcs-ilc's RSS from "
        "trial 500 to 999 grows +3.2 kB per 100 trials with both caches off and +23.8 kB per "
        "100 as shipped, the caches filling towards their bounds (`nice -n 5 python "
        "benchmarks/soak.py --trials 1000 [--tracemalloc F --trace-frames 0 "
        "--per-trial-samples --no-caches] --fit-from 500`, load 6-9). The +80 to +90 kB per "
        "100 trials recorded before, past trial 500, was the soak's own probe: it read the "
        "whole events file at every sample, a buffer 1.3 kB larger each trial that glibc "
        "put in the main heap (its mmap threshold had risen to 2.4 MB when pymavlink's "
        "2.4 MB dialect module was read at import); the probe now reads on from where it "
        "stopped (`test_the_soak_probe_reads_only_what_the_events_file_gained`). The mock's "
        "step history fills its 100 000-step cap by trial ~333 and settles after three "
        "rebuilds of its table (+9.2, +4.1, +10.2 MB at trials ~585, ~1415, ~3056), then "
        "keeps one size to step 3 000 000.",
        "",
        'Longer (BENCHMARKS.md, "Soak", 2026-12-18 12:48-13:53 UTC; `nice -n 5 python '
        "benchmarks/soak.py --trials 2000|3500 [--tracemalloc F --trace-frames 0 "
        "--per-trial-samples --cache-sizes]`, load 2-6): over 3500 lockstep trials CPU per "
        "trial is 80-100 ms in every decile and wall per trial -0.30 ms per 100 trials "
        "[95 %: -0.51, -0.07] from trial 1000; 7 fds, 5 threads. Every cache gcs-ilc or "
        "pymavlink holds by name is full at its bound by trial 255 (four "
        "`lru_cache(maxsize=256)` of the link's retry and budget arithmetic; the link's "
        "deques of 200 and 64), no module-level container grows, and numpy's and glibc's "
        "caches stop by trial ~1250-1500; then malloc's bytes in use grow by the learning "
        "history alone (48 B a trial, which `resume` needs). gcs-ilc's RSS: 121.6, 121.8, "
        "122.0 and 122.1 MB at trials 1000, 2000, 3000 and 3500 (+22.6 kB per 100 from "
        "trial 1000; +8.4 kB per 100 over the last 1000); at each commit after a collection, "
        "+10.4 kB per 100 over trials 1500-2999, 5.6 of it beyond the history, in heap pages "
        "touched for the first time: **not yet explained**, so that it stops is not shown. "
        "A flown trial's `.tlog` is fsynced once (at close, before its commit), not twice: "
        "about 1 ms a trial in fsync saved (3.71 -> 2.27 ms a trial, medians of 8 alternated "
        "runs of 300 trials, load 2.0-4.7), the same durability "
        "(`tests/link/test_tlog_fsync.py`).",
        "",
        "A closed link kept the queue of a subscription that ended after the last message it "
        "dispatched, in its per-kind queue cache: 7 objects more in the link's garbage as the "
        "flight's timing went (1204 against 1197), which failed the garbage-per-trial check "
        "at 1.8 a trial in 1 of 3 runs. `close()` now drops that cache: 1196 in each of 70 "
        "two-trial lockstep flights (load 2.6-4.5; "
        "`test_a_closed_link_keeps_no_queue_of_an_ended_subscription`).",
        "",
    ]


NOTES = """## What gcs-ilc does about it (and what it does not yet)

- Commands, the AUTOPILOT_VERSION request and mission-upload messages are retried every 4
  measured round trips, and given up only after as many unanswered tries *sent while the
  vehicle was heard* as make "all of them were lost" less likely than 1e-6 on the loss this link
  measured (docs/vehicle-protocol.md, "Retries, sized from the link"). Silence is waited out up
  to `vehicle.link_timeout_s`. A mission transfer is judged by its progress instead (a new item
  asked for or received, over the time the vehicle was heard) and started again after a bound
  sized the same way (docs/autopilots.md, "Mission transfer on a bad link"; below, "Mission
  transfer at 20 % loss").
- **Which code each row comes from.** The *code* column of the first table names the commit
  each cell ran on and the 1-min load then; *earlier* rows are from the runs described below
  and in earlier versions of this file, on older code, so a slowdown across the two compares
  two versions and two loads. The last round of reruns, each `python
  benchmarks/reliability.py matrix --quick --every-value --only ... --jobs 1` (one cell at a
  time, beside up to five other jobs, loads 15-20):
  - *98fcbcb* (before the mission-transfer change): the MAVSDK cells. Loss-free and the 5 s
    outage mid-trial held (15 and 36 s); at 5 % loss the campaign held but flew 5 of its 8
    trials again (174 s, 11x; the reasons were not recorded then, cells record them now), and
    rerun on *0d21460* (which changed nothing on that backend) it held with none flown again,
    in 131 s (8.5x): which trials a 5 % loss spoils on MAVSDK is not the same from run to run.
    The reboot cell stops with the reboot as its reason, as it should. The outage-during-upload
    cells held on this code too (32, 33 and 38 s), before they were rerun below.
  - *87eb351+*: the new outage cells on a 200 ms link (`--only "at latency 200 ms" --skip
    "upload,"`), stream transport: an outage of 5 s mid-trial and one of 20 s during the rest
    both held (56 and 72 s). The `+` was the mission-transfer change being written, which the
    stream transport does not use.
  - *e07efb7* (mission transfers retried on their own answer times, below): upload loss-free
    (23 s), loss 5 % (60 s) and 20 % (117 s) held, and so did the outages of 0.5, 5 and 20 s
    during the upload (37, 35 and 54 s). At 20 % loss that is 5.1x the loss-free cell at load
    17-18, over the issue's 3x (3.7x on the earlier code at load about 7, 14 and 52 s). The
    `latency 200 ms + jitter 50 ms + loss 5%` upload cell stopped after one trial, at 412 s:
    "rest_at: the vehicle made no step on our setpoints for 0.1 s". That is the rest's
    120 s timeout (`vehicle.rest_timeout_s`) running out: the ideal vehicle's rest pays a
    round trip per step (200 steps of about 0.5 s at this latency, more at load 20), and its
    last step was given only what was left of the timeout, so the message names the step, not
    the timeout. It held in 714 s on the earlier code at a lower load. Not run: the upload
    cells for outages on a 200 ms link (each longer than that one).
  - *952a3a0* (the ideal vehicle's rest windowed, below) against *d95c321* (before it), the upload
    loss-free and 20 % cells alternated, new then old, each pair side by side (`--only "loss-free
    [upload" --only "loss 20% [upload" --skip mavsdk --jobs 2`; the old code's tree run with the
    same command), load 16-18, with where each cell's wall time went (its `time_split_s` in
    `benchmarks/results/reliability-matrix.json`: rest, mission upload, verifying download,
    playback, the rest of the wall time). Loss-free: new 65.6 s (rest 1.5, upload 2.2, verify 2.3,
    playback 1.7, the rest 57.8); old 51.2 s (2.8, 1.4, 1.3, 2.6, 43.2). 20 % loss: new 139.2 s,
    2.1x (17.9, 27.9, 29.0, 5.8, 58.6); old 136.5 s, 2.7x (37.0, 21.0, 29.6, 4.8, 44.1). The rest at
    20 % loss took 17.9 s against 37.0 s (and 13 / 91 s in a pair at load 23-29 on 6dc720d, 29 / 43
    s at load 16-18 on c3dc601, steps of the same change); loss-free rests are a few seconds either
    way. The wall time did not drop with it: the mission transfer at 20 % took longer after the
    change (upload + verify 57 s against 51 s here, 126 / 46 s and 40 / 20 s in the other pairs)
    although `mission_transfer.py` is unchanged, and start-up and connect (the rest of the wall
    time) varied by more than the rest saved. A likely cause, not yet shown: the transfer's
    duplicate rule (`_absorb_s`) and first retries are sized from the lockstep step round trip,
    which the one-setpoint rest measured at every step, slow under load, and the windowed rest
    measures only from setpoints with none ahead of them, so duplicated requests are answered
    again. Most of every cell's wall time here is the rest of it (start-up and connect at
    load 17: 43-59 s of 51-139 s). The pairs' cells are in
    `benchmarks/results/reliability-rest-ab.json`. The `latency 200 ms + jitter 50 ms + loss 5%`
    upload cell on c3dc601 (the window's round trip not yet measured) stopped after one trial, 324
    s: its rest ran 100 s and gave up a step after 20 s; a mission upload and its download took 76 s
    each (252 exchanges of about 0.3 s).
- Mission transfers (upload and its verifying download) are retried on the answer times the
  link's mission exchanges measured, not on the lockstep step's round trip
  (docs/vehicle-protocol.md, "Retries, sized from the link"). A vehicle answers a mission
  message sooner than it makes a lockstep step and reports it, which is what the step's round
  trip measures; at 20 % loss a third of the exchanges fail and each waited 3 of those. At 200 ms of
  latency an answer takes longer than the 0.5 s cap, and every item was sent twice and each
  duplicate request answered again (`tests/reliability/test_mission_transfer_faults.py`: 13
  items re-sent of 6 through a 0.6 s proxy on the old code, at most 2 now; a 20 % seeded loss
  of mission messages ends the transfer on a retry under 0.1 s while the step round trip says
  0.2 s). Under load 15-20 the answers' own spread is wide, and the retry with it, so a gain
  in wall time at 20 % loss was not measurable here (the loss-free and 20 % cells above).
  - *Since 9b71bcc* (2026-12-18), against ff506ff (`python benchmarks/reliability.py transfer
    --against OLD_TREE --loss 0.2 --repeat 2 --seeds 1,2`, load 3-5; and `--seeds 3,4`, load
    5.5-6.6): a trial's upload + verify, median, 1.8 / 1.6 s against 4.9 / 5.3 s; the cell's wall,
    median, 33 / 39 s against 43 / 51 s; waiting out retries 75 % of the transfer's time against
    89-90 %. A failed try had doubled the retry from the first one (20, 40, 80 ms for one more
    loss; at 20 % each way 36 % of the exchanges fail and 13 % twice in a row), and the 10 ms floor
    was ten times the answers' p90 (1 ms, traced at load 2). Now the tries the measured loss
    explains (6 at 20 %: "all lost" above 1e-3) wait one plain retry each and only later ones
    double, with a 3 ms floor; the retry is computed again only when a new answer time, round trip
    or heartbeat arrives. Loss-free (`--loss 0`) the cell took 7-11 s on both, so the 20 % upload
    cell is 3.7x its loss-free run (4.8x before): still over the 3x asked, and its rests (about
    18 s) are most of what is left. `benchmarks/upload.py --against` (600 items, pymavlink, load
    2.7-3.3): 163 / 196 ms upload / verify loss-free against 454 / 228 ms, 785 / 697 ms at 10 %
    against 2233 / 2034 ms, with the same 149 items sent again.
  - *Since 2f9e5f0* (2026-12-18): **wall time at 20 % loss within 3x the loss-free run, met on
    every cell measured.** Old (68166a8) and new alternated three times in one run, per cell,
    seed 1, 3 trials (14:29-14:35 UTC, load 0.4-0.8): upload (ideal vehicle) 11.3-12.7 s against
    4.5-4.9 s loss-free, 2.4-2.6x (old 2.4-2.8x); stream 8.9-9.0 s against 3.7 s, 2.4x (old
    22.2-22.8 s, 6.0-6.4x); px4 stream 8.5-8.9 s against 3.6-3.8 s, 2.3-2.4x (old 5.8-6.0x).
    Every cell held with the loss-free run's norms and no trial flown again. The matrix cells on
    the merged code (512d189, `--only "loss-free [" --only "loss 20% [" --jobs 1`, 14:36-14:37
    UTC, load 0.3-0.5; the table above): upload 12.1 / 4.5 s (2.7x), stream 9.4 / 4.1 s (2.3x),
    px4 8.6 / 3.9 s (2.2x), ardupilot 10.0 / 3.5 s (2.9x). Three things went:
    - the stream rest asked for a lost report one copy at a time, and each ask waited 30 ms and
      20 ms of quiet even after the report came (6.0 of 8.5 s of rests): it now stops once the
      report is in, and asks in 3 copies at 20 % loss (`TelemetryService._request_past_reports`);
    - clock probes need 5 messages through, 1 in 3 whole at 20 % loss, and went one a round:
      they go in copies on a lossy link (4 at 20 %, 1 on a clean one; `VehicleClock._probe_copies`);
      the lockstep take-off's prepare fell from 5.8 to 1.7 s;
    - the ideal vehicle's windowed rest timed setpoints that had waited while gcs-ilc read a
      step's other reports as round trips, and its probe timeout climbed (0.05, 0.18 s, then
      more): about one upload cell in two rested 6-7 s instead of 2 s, on the old code too
      (3.3-3.45x in such runs); traced rests 2.7-7.0 s before, 3.0-3.2 s in 4 of 4 runs after.
    `tests/link/test_lossy_waits.py` (no timing) fails on the old code. These loads are far
    below the 15-20 of the figures above; at such a load the ratio has not been measured again.
    What is left at 20 %: the mission transfer (upload + verify 3.8 s), connect (1.8 s, 1.0 s of
    it the fixed `vehicle_listen_s`) and px4's parameter read (1.0 s, its fixed timeout).
    *Rerun on 3ad381d* (2026-12-18 17:05 UTC, load 1.2, the same command; the table above): every
    cell held, and every cell got faster, the loss-free ones more (this stop's start-up, exit and
    lockstep window work): loss-free upload 3.7 s, stream 2.8, px4 2.7, ardupilot 2.9; at 20 %
    11.6 s (3.1x), 8.2 (2.9x), 7.9 (2.9x), 9.2 (3.2x). So the ratio now sits at the 3x line
    (two of four cells above it) with the lossy cells faster than when it was met; what they
    keep is the fixed waits named above. With 6 trials a cell and two seeds (the full matrix,
    `matrix --only ...` without `--quick`, 16:55 UTC, load 0.7-1.2), the 20 % cells on 3ad381d
    against the code before this stop's changes (21b899b) in the same minutes, seeds 1 / 2: upload
    18.3 / 21.8 s against 20.4 / 23.2 s, stream 11.8 / 13.1 against 13.3 / 14.0, px4 10.7 against
    12.5, ardupilot 12.7 against 14.4; with the lockstep window's half top-up and minimum of 16
    undone, 19.9 / 21.7, 11.8 / 12.8, 11.5 and 12.7 s: the window changed little under loss.
  - *A one-way outage of the uplink mid-upload*: PX4 drops an upload 5 s after the last message
    it received, silently (STATUSTEXT "Operation timeout", no MISSION_ACK), then answers a late
    item with ERROR; ArduPilot cancels after 8 s (OPERATION_CANCELLED). gcs-ilc stopped with
    `VehicleRefused: MAV_MISSION_ERROR` on the first; it now starts the transfer over
    (`test_a_one_way_uplink_outage_mid_upload[px4|ardupilot]` through a proxy that drops only
    ground-to-vehicle traffic for 6 s; the px4 case fails on the old code, the ardupilot one
    passes on both, since ArduPilot has not dropped the upload by then). An ERROR in answer to the
    last item sent again (ArduPilot, its final ACCEPTED lost) ends the upload, and the mission is
    then always downloaded to check it.
  - *An upload's answer that may be the vehicle's own timed re-request* (PX4 asks again every
    250 ms, ArduPilot every 1 s, the ideal mock every 0.5 s) is no longer measured as an answer
    time (`MissionExchanges.answered` / `duplicate`, `VEHICLE_REQUEST_RETRY_S`). Such
    re-requests had made the answers' p90 0.505 s on a lossy link and the retry 1.5 s, longer than
    the 3 s the ideal mock keeps a silent transfer, so transfer after transfer was dropped and
    started again: the occasional CI-subset run 100-160 s longer than its neighbours (below).
    `test_a_lossy_transfer_retries_on_its_answer_times_not_the_step_round_trip` beside a busy
    loop, load 2.6-4.8: old code 1 of 12 runs 214.8 s (7 and 5 restarts in its two uploads, the
    others 4.7-8.6 s); new code 26 of 26 runs 3.9-8.2 s, median 5.3 s, no restart. The test now
    asserts no restart and an answer p90 under the vehicle's retry; scripted sequences
    (`tests/link/test_mission_exchanges.py`) pin the rule.
- A vehicle whose `time_boot_ms` goes back by more than 5 s rebooted (or was replaced by a
  restarted mock): gcs-ilc stops with that reason and never re-arms it. The MAVSDK backend
  does the same (its MavlinkDirect messages go through the same dispatch): the matrix's
  `mavsdk: vehicle reboot` cell stops with that reason.
- Lockstep stream trials keep several setpoints in flight (each names its step: a sitl-mock
  extension, docs/autopilots.md "Lockstep"; the window covers one measured round trip, 4 to
  32), and so do the px4/ardupilot rests, never past the earliest step the rest can end at (so
  the vehicle makes the same steps on the same setpoints: the default mission still prints
  final |e| = 1.29352e-05). A step not confirmed is given up after a budget sized from the
  measured round trip and loss (clock-probe tries enough that "all lost" is below 1e-6, each a
  step timeout plus two round trips; at least the old 3 s, at most `vehicle.link_timeout_s`),
  where a fixed 3 s stopped every `latency 200 ms + jitter 50 ms + loss 5%` cell and
  ardupilot at 40 % loss in the rest ("the vehicle made no step on our setpoints"; upload
  "kept falling back to AUTO.LOITER"). Rerun with the fixes (`python benchmarks/reliability.py
  matrix --quick --every-value --only "latency 200 ms + jitter 50 ms + loss 5%" --jobs 2`, then
  `--only "px4: loss 40%" --only "ardupilot: loss 40%"` and the upload cell alone:
  the stream, px4 and ardupilot 200 ms cells complete with learning equal to the loss-free
  run's (137, 108 and 108 s), and so do px4 and ardupilot at 40 % (208 and 188 s) and the
  default mission's stream at 40 % (px4, 170 s; `--only "loss 40% [stream" --skip px4 --skip
  ardupilot`; it had stopped waiting for ATTITUDE reports). At 40 %
  ardupilot had stopped before its first rest too: a clock probe is 5 messages through (one in
  13 answered at 40 %) but was given up after a request's tries, the take-off's waits ran out
  of wall time while the vehicle's clock had not moved, and the ATTITUDE rate check's lower
  quartile read 75 ms for ArduPilot's 50 ms stream (3 in 11 intervals unlengthened): probes
  now get the tries 5 messages need, lockstep waits are bounded by vehicle time (advances that
  moved the clock) and the steps' budgets, and the rate is the 10th percentile of more
  reports. The upload cell on the ideal vehicle completes too, learning equal to the loss-free
  run's, in 714 s: its rest stays one setpoint per round trip; a lost report had made
  the next setpoint wait 4 round trips, past the vehicle's 1 s setpoint timeout (the mock then
  counted it in wall time, even in lockstep; now on vehicle time), and now waits no longer than
  that timeout allows, with each probe carrying a copy of the setpoint naming its step (a copy
  of a step made is dropped); OFFBOARD denials are counted in a row, not over the whole rest.
  The stream loss-free cells and px4/ardupilot at 20 % were rerun on the same code (`--only
  "loss-free [stream" --only "px4: loss 20%" --only "ardupilot: loss 20%" --jobs 2`): all
  held, in 22 / 22 / 17 s loss-free (was 38 / 46 / 36 s: the rests no longer pay a round trip
  per step) and 36 / 32 s at 20 % (was 136 / 48 s). The other stream rows are from earlier
  code, so their slowdowns against these loss-free rows mix two versions. The upload
  loss-free and 20 % cells (`--only "loss-free [upload" --only "loss 20% [upload" --skip
  mavsdk --jobs 2`, load about 7) held in 14 and 52 s (were 79 and 216 s at load about 15), so
  the 200 ms upload cell's 714 s is about 50x: the ideal vehicle's rest of 200 steps pays a
  round trip per step.
  The take-off still pays a round trip per TIMESYNC step (most of these cells' wall time), and
  so do the ideal vehicle's rest and the upload transport's mission transfer.
- Found by the matrix run on main (the last table) and fixed:
  - a mission upload that lost the link in mid-transfer was given up once the vehicle, back,
    ignored the old transfer's next item (the vehicle drops a transfer it hears nothing of:
    PX4 after 5 s, ArduPilot after 8 s, the mock after 3 s; docs/autopilots.md, "Mission
    transfer on a bad link"): now the transfer starts again from MISSION_COUNT (at most 3 times
    in a row without an answer); a MISSION_ACK ERROR after 5 s of silence, OPERATION_CANCELLED
    and ArduPilot's INVALID_SEQUENCE for a duplicated item are no longer refusals
    (`tests/reliability/test_mission_transfer_faults.py`). The mission download (verify) now
    rides through an outage as the upload does (it gave up after 2.5 s);
  - the reports lost in an upload trial (a 0.5 s outage lost 82 samples) were asked for again
    in one burst of up to 600 requests: the mock answers each with two datagrams, its UDP send
    buffer (208 KiB) held about 200, and the rest were never sent (264 requests, 100 answers,
    the next rounds none), so the trial was flown again. Now 32 requests at a time, each window
    waited for while answers keep coming, in as many rounds as the measured loss needs;
  - an upload trial ended at 3 s without a heartbeat although the vehicle plays it on its own:
    it now waits through silence up to `vehicle.link_timeout_s` and asks for what was lost;
  - px4 stream cells at 5-40 % loss stopped before the first trial: the attitude-rate check
    took the median interval, which loss lengthens (76 ms measured for a 50 ms stream at 20 %
    loss: the lower quartile now); the lockstep step was measured across a TIMESYNC retry (two
    steps) and TIMESYNC was asked only 4 times (now until the measured loss cannot explain the
    silence); a rest step whose probe ACK was lost waited 3 s and stopped the campaign (a
    probe re-sent every step timeout kept its count of unacknowledged probes above zero); a
    3 s heartbeat gap during a px4 rest stopped the campaign (now the rest keeps stepping
    through an outage up to `vehicle.link_timeout_s`); the start's waits (ATTITUDE rate,
    takeoff) stopped at a 3 s heartbeat gap too (now at `vehicle.link_timeout_s`).
- Found by the matrix's loss cells on the px4 and ardupilot personalities (stream, lockstep)
  and fixed (`tests/reliability/test_lockstep_loss.py`: at 20 % loss the trial equals the
  loss-free flight's sample for sample, on both):
  - a lost ATTITUDE at a sample instant was interpolated from the reports 50 ms either side
    (px4 at 5 % loss learned 4.71414 and 4.71396 where the loss-free run learned 4.71484). In
    lockstep every instant has its own report (the report interval divides the step), and the
    vehicle's clock is past it once the step's reports are in (a probe after the step answers
    96 ms into it), so it cannot be had from a real autopilot (PX4 and ArduPilot ignore
    REQUEST_MESSAGE's p2 for ATTITUDE and send their current one; docs/autopilots.md). Now only
    the report at the instant is the sample, and a lost one is asked for again after the trial
    with REQUEST_MESSAGE p2 = its `time_boot_ms`, an extension the mock's px4 and ardupilot
    personalities answer in lockstep as the ideal vehicle does; a vehicle without it leaves
    the sample missing and the trial is flown again;
  - a clock probe acknowledged whose answer was lost was read, one step timeout after the ACK,
    as "the clock stood still", and the setpoint sent again made the vehicle step twice on it;
    with ACKs counted to pair answers with probes, a lost ACK or a reader starved for a few step
    timeouts paired an earlier step's answer with this step's probe, with the same result (once
    even loss-free, on the loaded machine). Each probe is now followed by a PING whose seq names
    it: only its ACK, then an ATTITUDE, then that PING's reply answer it, anything less is
    probed again. A first version took the ACK and ATTITUDE before the reply in either order,
    and in one 20 % loss run an older report before a lost answer's ACK passed for the answer:
    the setpoint was sent twice, the step count was left one behind, a later lost setpoint
    then passed as stepped, and the two balanced, so a trial with a shifted record was valid
    and learned from (4.75166 against 4.71484). Now also a report from a step after the one
    counted makes the trial invalid (and the count follows the vehicle);
  - the check after a trial that the vehicle made one step per setpoint retried its TIMESYNC,
    and a retry steps the vehicle again: a lost answer read as a doubled setpoint (ardupilot at
    20 % loss: 4 trials in a row). Now one TIMESYNC; without its answer the clock is read with a
    probe, which does not step it;
  - px4's takeoff at 20 % loss never finished: the wait for reports lagging the vehicle's clock
    took no step until they came, and the lost ones never do (the clock at 5.5 s, the last
    report 5.15 s, no step for a minute). Now it waits once per report, then steps;
  - a 3 s heartbeat gap (three lost in a row) spoiled a lockstep trial although the vehicle was
    confirming every step; in lockstep only a reboot or `vehicle.link_timeout_s` of silence
    ends a trial now.
- The loss rows of the first table (loss-free, 5 % and 20 %, upload and stream, px4 and
  ardupilot) were rerun on this code with `--only` at 1-min loads of 8-16 (other jobs on the
  shared machine); the other rows are from the earlier run at load about 2, so a slowdown
  across the two (e.g. the outage rows' 0.4-0.6x) compares machine loads, not gcs-ilc.
- The mission upload and its verifying download wait 3 measured round trips for an answer,
  not 8, once heartbeats are measured missing (5 % or more; a clean link keeps 8): at 20 % loss
  a third of the exchanges fail and each waited for an answer that was not coming. Measured
  twice, both times at 1-min loads of 10-16 (other jobs on the machine, and the test suite
  beside the second): 68 s loss-free against 177 s at 20 % loss (2.6x), then 79 s against
  216 s (2.7x; the table). The 5.2x before was measured at load 2, where the loss-free cell
  took 21 s: the two ratios were not measured alike, and the 3x was not checked on a quiet
  machine.
- The ideal vehicle's lockstep rest (the upload transport's; `offboard.py`
  `_rest_window_lockstep_step`) keeps several setpoints in flight once the vehicle follows
  them, as the px4/ardupilot rests do and under the same bound (never one past the earliest
  step the rest can end at, so it makes the same steps on the same setpoints:
  `tests/reliability/test_slow_rest.py`, the ideal case, at 200 ms the same steps and a
  byte-identical trial after the rest). One setpoint a round trip, a lost setpoint or report
  cost a step timeout each, most of the rest's time at 20 % loss. Now a step's reports missing
  when a later step's came are lost (the link keeps their order: no wait), and a step late by
  1.5 round trips gets a copy of its setpoint (a copy of a step made is dropped) with a plain
  REQUEST_MESSAGE, whose late answers a later one-setpoint step no longer takes for its own.
- At 20 % loss the ideal vehicle's lockstep rest spent most of its time asking again for lost
  reports: a third of its steps lose a report, and each try of `_rest_reports_again` (one
  REQUEST_MESSAGE, p2 = the step) went unanswered one time in three and then waited a retry
  interval (4 round trips, at least 0.1 s): 13.6 s of the 3-trial upload cell's 17.8 s of
  rests. Each try now goes out as several copies at once, as many as make "all unanswered" no
  likelier than 5 % on the measured link (3 at 20 %, at most 4, 1 on a clean link;
  `_request_copies`), and on a link that loses a try in 4 or more the rest's windowed setpoints
  go twice (the vehicle drops the copy of a step made or kept, so a lost one seldom holds the
  window up for a probe timeout). Trials still send each setpoint once, the vehicle makes the
  same steps on the same setpoints, and the norms are identical
  (`tests/link/test_rest_reports_again.py`). `python benchmarks/reliability.py transfer --loss
  0.2 --repeat 2 --seeds 1 --against OLD_TREE`, 3 trials, 2026-12-18 08:09-08:11 UTC, 1-min load
  2.4-3.3: 14.7 / 16.8 s (rests 2.0 / 2.4 s) against 29.7 / 30.5 s (rests 16.5 / 17.2 s) on
  a8f56b5, loss-free 7.1-9.6 s: 1.9x (3.6x before). The 6-trial cell, old and new alternated one
  at a time, 08:06-08:09 UTC, load 2.1-3.2: 20.1 / 21.7 s (rests 4.5 / 4.9 s) against 47.6 / 49.6
  s (rests 31.6 / 31.6 s), loss-free 6.4-8.9 s: **2.8-3.0x, within the 3x asked only just**.
  What is left at 20 % is mostly the mission transfer (upload + verify 7.4-9.3 s of about 21 s).
  The px4/ardupilot rests ask again through `_request_past_reports` one copy a try, as before.
- Not fixed yet:
  - a lockstep trial whose closing TIMESYNC went unanswered after its last setpoint was sent
    again is flown again: its clock, read without stepping it, cannot tell the TIMESYNC's step
    from a doubled last setpoint (the table's runs took that rule for any setpoint sent again
    in the trial, and flew 2 of 5 trials again at 5 % loss; it is the last one only now, since
    an earlier doubled one shows as a report from a step ahead);
  - the 40 % loss upload cell completes, in about 10 minutes (3 of 6 trials invalid, each a
    single sample missing; measured before the last change to the report recovery, which
    addresses exactly that);
  - the 200 ms upload cell on the ideal vehicle now holds (952a3a0, load 18 to 4: 567 s,
    3 trials, none flown again; it stopped after one trial at 412 s on e07efb7): its four rests
    took 31 s in all, where each paid 200 round trips of about 0.5 s; 472 s of it are the
    mission upload and download (241 and 231 s, 252 exchanges each way a trial, one a round
    trip as the protocol has it). The upload cells for outages on a 200 ms link were not run
    (each at least as long).
- Another vehicle on the link: `vehicle.system_id` names the vehicle, and only its messages are
  taken; with none named, connect refuses when it hears autopilots of two systems within 1.5
  heartbeat periods (`tests/reliability/test_two_vehicles.py`, two sitl-mocks on one port). The
  ground station's UDP socket asks for a 4 MiB receive buffer, so a flood does not overflow it
  while the reader thread waits for a core. Both were defects of
  `tests/reliability/test_hostile_link.py` (in full-suite runs a flooded trial lost one of its 60
  reports, and once the proxy's forged system 2 was taken for the vehicle); it now names its
  vehicle and passed 5 of 5 runs in a row with both cores kept busy (`python -m pytest
  tests/reliability/test_hostile_link.py::test_garbage_floods_and_other_systems_are_ignored`
  five times beside two `python3 -c 'while 1: pass'`, on the shared 2-core Xeon at load average
  11.7), each with its first trial valid, and is no longer marked load-sensitive.
- In lockstep a step is judged only once all its reports are in: after each step gcs-ilc
  waits (one step timeout at most, so only a report really lost costs time) for the rest of
  that step's reports. Until then a busy core could delay the reader thread's hand-over of a
  step's POSITION_TARGET_LOCAL_NED past the next setpoint, so the rest ended one step later
  and the trial started at another vehicle time (`tests/reliability/test_determinism.py`, now
  run in every suite). The ideal mock's offboard timeout (`--offboard-timeout-s`, 1 s) was
  left on the wall clock then; since 2026-12-17 it counts vehicle time in lockstep, as PX4's
  and ArduPilot's do on a lockstep simulator's clock (docs/autopilots.md, "Setpoint timeouts
  in lockstep"), so a ground station stalled between steps no longer finds the vehicle in
  AUTO.LOITER (`tests/sitl/test_lockstep_pause.py`).

### The CI subset: `python -m pytest -q tests/reliability`

13 tests (the crash, determinism, hostile-link, two-vehicle and mission-transfer-fault tests),
run 5 times in a row beside one `python3 -c 'while 1: pass'` on the shared 2-core Xeon (other
engineers' jobs running too; 1-min load average at the end of each run in brackets): 89.8 s
(2.4), 80.1 s (2.9), 106.4 s (4.2), 83.9 s (3.7), 79.3 s (3.5) of wall time, all under the 3
minutes asked, so nothing was trimmed; the slowest test is the new mid-upload outage (14 s, a
4 s blackout it must ride through). **4 of 5 passed**: run 4 failed
`test_determinism.py::test_two_lockstep_flights_under_load_are_byte_identical[stream]`
(`0000.npz: vehicle_time_ms differs`: trial 0 started at 20.3 s of vehicle time in one flight
and 20.2 s in the other, so a rest ended one step later). Two causes in
`gcs_ilc/link/offboard.py`, both from the lockstep step timeout (4 round trips, 10 ms on
loopback) being shorter than a busy core can starve the reader thread:
- `_await_step_reports` gave up on a step's late reports after one step timeout, so the rest
  judged that step one setpoint later and ended a step later. On a link that has not yet lost
  a report it now waits up to 0.5 s (`CLEAN_LINK_REPORT_WAIT_S`); after the first report
  really lost, one step timeout as before.
- A clock probe's ATTITUDE (REQUEST_MESSAGE, which does not step the vehicle) could arrive
  late, during the next step's own probe, and be read as "the clock has not moved: the
  setpoint was lost", so the setpoint was sent again and the vehicle stepped twice. Probes are
  now kept in the order sent; only the answer to a probe sent after this step's setpoint
  shows the setpoint lost.

After the fix, the same 13 tests 5 times in a row beside two `python3 -c 'while 1: pass'`
(one was meant; one left running from the runs before made it two, so both cores were busy):
**5 of 5 passed**, 89, 81, 83, 83, 83 s (1-min load 2.8-3.1); before them the determinism test
alone 6 of 6 beside one more spinning process (its own keeps the other core busy).

Later, `tests/reliability/test_lockstep_loss.py` (2 tests: px4 and ardupilot, a loss-free and
a 20 % loss flight each) joined the subset: all 15 passed in one run of 345 s at a 1-min load
of about 10, beside a matrix run (the slowest there, three crash tests, took 29-46 s each);
the two new ones took 39 s and 30 s. The 3-minute figure was not remeasured with them.

Remeasured with the subset as it is now, 27 tests (the window tests of
`tests/reliability/test_lockstep_window.py` and the slow-TIMESYNC tests joined it): `python -m
pytest -q -rf --durations=15 tests/reliability` 5 times in a row beside one `python3 -c 'while
True: pass'`, on the shared 2-core Xeon with other engineers' jobs running (1-min load average
3.6-12.1 at the end of each run). Before it, one run on the code before the cut below: 27
passed, 440 s wall, 77 s of CPU (load 10.8). The 5 runs: wall (pytest's own figure in
brackets), CPU of pytest and its sitl-mocks, result:

| run | wall (pytest) | CPU | 1-min load at the end | result |
|---|---|---|---|---|
| 1 | 409 s (386 s) | 68.7 s | 12.1 | 26 passed, 1 failed: window through loss, ardupilot (W) |
| 2 | 435 s (418 s) | 71.4 s | 9.7 | 27 passed |
| 3 | 322 s (309 s) | 64.8 s | 8.4 | 26 passed, 1 failed: lossy lockstep stream, ardupilot (L) |
| 4 | 311 s (300 s) | 67.5 s | 8.3 | 26 passed, 1 failed: the same as run 3 |
| 5 | 249 s (240 s) | 47.2 s | 3.6 | 27 passed |

(W): `test_lockstep_window.py::`
`test_a_window_through_loss_records_what_one_setpoint_at_a_time_does[ardupilot]`; (L):
`test_lockstep_loss.py::test_lossy_lockstep_stream_learns_what_the_loss_free_one_does[ardupilot]`.

**Neither the 3-minute target nor 5 of 5 is met on this machine at this load.** A run takes
47-71 s of CPU, so the wall time is mostly waiting for a core. The slowest tests (range over
the 5 runs): the four 20 % loss flights of `test_lockstep_loss.py` and `test_lockstep_window.py`
(18-54 s each), the crash tests (10-29 s, `test_crash.py`), the mid-upload outage (15-23 s, a 4
s blackout it must ride through), the slow-TIMESYNC tests (4-22 s), the determinism test (8-19
s) and the flood test (6-12 s). What was cut, in the tests
only: the 20 % loss flights rest 20 samples before trial 0, not the mission's 200
(`vehicle.rest_samples=20`; it is the trial that is compared). Most of such a flight is the
takeoff through 20 % loss (18.6 s of wall of a 40 s flight, against 2.2 s loss-free, at load
17): that is the product's, and the tests still ask it to succeed.

The three failures are all the ArduPilot personality's 20 % loss flight stopped by gcs-ilc in
`prepare`, before the rest or any trial (so not from the shorter rest): stops the issue's
target (every cell up to 20 % loss completes) rules out, which the tests rightly fail on:
- runs 1 and 4: `ATTITUDE arrives every 88 ms of vehicle time (11.4 Hz), below twice the sample
  rate (20 Hz) even after MAV_CMD_SET_MESSAGE_INTERVAL` (`_check_attitude_rate`: the lower
  quartile of the intervals of at least 12 fresh reports of a 50 ms stream; at 20 % loss most
  intervals would have to span a lost report for it to reach 88 ms: not diagnosed);
- run 3: `takeoff: vehicle answered MAV_RESULT_FAILED`: the answer to a retried NAV_TAKEOFF
  whose first ACK was lost (ArduCopter refuses a takeoff while not landed). `_takeoff` then
  asks `_climbing` to see the climb within 1 s of vehicle time or 2 s of wall time; on a loaded
  machine through 20 % loss that budget ran out.

Both are in the product (`gcs_ilc/link/flight_ops.py`), left for its owners. That test alone
(`...test_lossy_lockstep_stream_learns_what_the_loss_free_one_does[ardupilot]`), 3 times
beside one busy loop, passed 3 of 3 both with the 200-sample rest and with the 20-sample one.

After those stops were fixed (the takeoff's steps closed by a PING, so every report of a step is
read before "done?"; the ATTITUDE rate from more reports at the 10th percentile; the step
budgets sized from the measured round trip and loss) and the 20-sample rest reverted (with 20
steps the heading is still settling when the trial starts, and through 20 % loss beside a busy
core the ArduPilot window test once had all 61 samples off, the first by 0.057 deg: the rest's
last step differed from the loss-free flight's; not yet diagnosed), the subset as it is now, 36
tests, on two workers as the README's test command runs it: `python -m pytest -q -rf -n auto
--dist worksteal tests/reliability` 5 times in a row beside one `python3 -c 'while True:
pass'`, nothing else running (1-min load average at the end 1.7-2.4): **5 of 5 passed**, in
97, 87, 88, 98 and 102 s of wall time, **under the 3 minutes asked**.

The subset grew to 47 tests (the rest judged by its step-start report, the mission-transfer
retry tests, the garbage-per-trial tests). The same command 5 times in a row on a fresh clone
of d922ffc, beside one `python3 -c 'while 1: pass'`, nothing else running, from 2026-12-17
23:55 to 12-18 00:07 UTC (1-min load average at the end 2.0-2.2): **5 of 5 passed**, in 139,
149, 147, 147 and 143 s of wall time, under the 3 minutes.

Then 55 tests (the lossy determinism tests and the loss draw's own, the ideal vehicle's windowed
rest; one of them, the ideal vehicle's lossy determinism case, skipped as `load_sensitive`).
The same command 5 times in a row on a fresh clone of 45b7b7b beside one busy loop, nothing
else running, 2026-12-18 02:48-03:04 UTC (1-min load average at the end 1.7-1.9): **5 of 5
passed**, in 151, 154, 143, 145 and 251 s of wall time: four under the 3 minutes, the fifth
not. What took the fifth 100 s longer was not found: a sixth run with `--durations` took
146 s with no test above 18 s, and `tests/reliability/test_mission_transfer_faults.py`, 25 s
alone, once took 266 s beside two busy loops the same evening. A stall of that size is a defect
on record here, not yet diagnosed.

Then 63 tests (the stalled-transfer tests, the stalled-ground determinism pair, and the ideal
vehicle's lossy determinism case no longer skipped). The same command on a fresh clone of
713caf7 beside one busy loop, nothing else running, 2026-12-18 05:34-06:01 UTC (1-min load
average at the end 1.1-2.2): a first run took 353 s (63 passed; without `--durations`, so what
took it long is not known, like the 251 s run above); one run with `--durations=25` took 192 s,
no test above 22 s; then 5 in a row with `--durations=8`: **5 of 5 passed**, in 187, 186, 187,
178 and 159 s of wall time. **Over the 3 minutes asked** in four of those five, by up to 7 s:
the subset grew by 8 tests, and its slowest tests (the px4 lossy determinism pair, 22 s; the
20 % loss flights, 16-18 s each) are flights the targets ask for. The occasional run 100-160 s
longer than its neighbours stays a defect on record, not yet diagnosed; the 353 s run was on
code where a stalled mission transfer is bounded (`ProgressWatchdog`), so it was not a transfer
that never ended.

### Tests once marked load-sensitive

One is marked now (2026-12-18): the px4 companion's real-time fly-equals-simulate test. On this
machine (a 2-core VM, AMD EPYC by /proc/cpuinfo) the whole virtual machine sometimes pauses for
50-100 ms, several times a minute (a SCHED_FIFO script sleeping 10 ms overslept by 50-100 ms
4-14 times in 20 s at load 3.2-3.8; on 2026-12-18 09:55-10:45 UTC the same probe saw none in 30
s at load 10.0, nor in 10 s at 11.8 and 5.9: the pauses come from the host, not from the VM's
own load). At 0.1 s samples such a pause is half a sample, and the player rightly stops the
trial as late (reason 8). The two real-time tests of `tests/onboard/test_companion_sitl.py`
failed at random from it: the outage test (its trial stopped as late three times in a row) and
the autopilot-loss test (reason 8 before 10, and no retry once its mock is stopped). What they
check holds at any sample time, so they now fly 0.5 s samples (the outage test: 12 samples, the
1.5 s outage in the first half) and 1.0 s (the autopilot-loss test: half a sample is its 0.5 s
autopilot timeout), where a 100 ms pause is a fifth of a sample or less. Their checks are in
samples, as the player's rule is: every sent stamp within [0, Ts/2) of t0 + k Ts; the mock's
accepted setpoints from sample 0 on are the trial's samples, once each and in order, each within
Ts/2 of its stamp; the target at every plant instant is the last sample that arrived. They still
fail on the faults they guard (sample 5 sent with sample 4's heading; the autopilot-loss check
removed gives stop reason 3, not 10), and they run in every suite again: 15 of 15 runs of the
file passed beside one `python3 -c 'while 1: pass'` (load 5.8-9.1). With the test's process tree
stopped (SIGSTOP) 60-110 ms about once a second, runs alternated, the old file failed 2 of 5
(its passing runs took 50-82 s, retrying trials stopped as late) and the new one passed 5 of 5
in 19-21 s. `tests/onboard` beside a busy loop: 140 s with them (load 2.2-4.9), 116 s without
(load 4.7-5.7). The fly-equals-simulate test (it flies late trials again, up to 20) failed twice
after the flight: `trial_arrivals` found no arrivals for a valid trial, once 25 ms late. It was
not reproduced in 22 runs: 7 beside a busy loop (load 8-12), 7 with its process tree stopped
20-60 ms every 0.4-0.7 s, 5 with only the ground station stopped 80-400 ms every 1.5 s, and 3
two-worker runs of `tests/onboard`. The limits on arrival times are lower bounds only and t0 is
the companion's own stamp, so such a failure means a sample's setpoint is missing from the
mock's accepted ones (lost, or arrived outside OFFBOARD, where PX4 drops it). Since 2026-12-18
the mock, run with `--trace-drops`, traces every setpoint it drops (row k = -3, with the reason:
outside OFFBOARD, frame, force, invalid) and every mode change (row k = -4). The test asserts
that from the vehicle's switch to OFFBOARD to each valid trial's end there is neither, and the
failure message lists the drops near a missing sample. The candidate (a brief Hold then OFFBOARD
that the player missed, because it judged only the last heartbeat of a turn) was checked:
nothing in this test sends OFFBOARD during a trial, but the player now judges every HEARTBEAT as
it is routed, and such a trial stops with reason 1. Found and fixed on the way: after a Hold,
the last heartbeat (1 Hz) could still say OFFBOARD, and a start took it and streamed into Hold;
a start now asks for OFFBOARD and a HEARTBEAT and runs only on one received after it. Also
fixed: a sample's stamp could be read before a turn's heartbeat and TIMESYNC work (10 ms of it
made a 49 ms late sample read 39 ms); it is now read just before the send. Each fix has a
scripted test that fails on the old code. Since then: 10 of 10 runs passed beside one `python3
-c 'while 1: pass'` (load 1.9-2.4, 34-47 s each) and 5 of 5 beside two (load 7.4-9.4, 78-142 s).
**Found and fixed (2026-12-18): the random failures came from the px4 mock's clock, not the
player.** In real time the mock's loop read its clock, brought the vehicle up to it, and only
then read its socket: what it read was handled, flown and traced at that older time, so when
the mock was not run between the two (a VM pause, SIGSTOP) a setpoint sent during the pause
acted before it was sent. Samples 50 and 51 both "arrived" 4977.5 ms after t0 while sample 51
left the companion at 5100 ms (1 ms late). PX4 stamps what it reads with the time it reads it
(docs/autopilots.md, "Fly equals simulate, per trial"). With the mock or the companion stopped
50-150 ms at random every 1.5-4 s beside one `python3 -c 'while 1: pass'` (12:51-12:59 and
13:41-13:54 UTC, load 3.2-5.2): **3 of 17 runs failed** that way, each a sample traced 87-123
ms before it was sent. With the mock reading its clock again after the socket
(`sitl_mock/server.py` `Server._receive`; `tests/onboard/test_mock_arrival.py` fails without
it), same conditions: **15 of 15 passed** (12:59-13:16, load 2.1-5.0; 21 late trials stopped
and flown again); with the ground station also stopped 50-500 ms: **12 of 12** (13:16-13:28,
load 3.6-4.2); beside two busy loops: **10 of 10** (13:28-13:38, load 4.1-6.5). A sample's
arrival minus its send stamp was at least 0.1 ms in all 27 runs measured, against down to
-123 ms before. The test runs in every suite again, and no test is marked `load_sensitive` any
more (the marker is gone). Fixed in the companion on the way, each with a test that fails on the
old code: a USER_1 retransmitted after a trial ended flew the trial again; the ground station's
TIMESYNC answers were taken as the companion's own (150 ms off from a ground 0.3 s behind, 40 us
on one computer); the offset kept the fastest answer ever, so it stopped following a drifting
clock (1.5 ms behind after 30 s at 50 ppm). The `load_sensitive` marker (it skipped a test
unless `GCS_ILC_LOAD_SENSITIVE=1`) was there because a suite that can fail at random blocks
every change, and such a test is a defect, not a test to relax. The
ones marked before were fixed at their cause and run in every suite again: the two above,
lockstep determinism and the flood test (above), the ideal vehicle's case of the lossy
determinism test (under "Determinism" below), and the following.

The PX4 companion player's two real-time tests
(`tests/onboard/test_upload_players.py` through 20 % ground-link loss and a 3 s outage,
`tests/onboard/test_companion_sitl.py` through a ground outage). Their defects were:

- the ground station asked for the whole record at once, 600+ reports in one burst, and a
  starved receiver's socket lost the same tail on every one of its 20 requests; and the
  record could lack an ATTITUDE before sample 0 when the preroll was shorter than one report,
  which no request could fill. Now the record is fetched window by window (at most 1 s each,
  in turn) until whole, given up only after 100 round trips (at least 5 s) of a working link
  with nothing new, or at `vehicle.link_timeout_s`; the companion keeps 3 samples of ATTITUDE
  from before the start, and its record until the next trial starts.
- at normal priority the player's setpoints left late on a busy machine: with both cores busy
  (load 17-20), 4 of 5 trials stopped on a setpoint half a sample late (`python
  benchmarks/companion_lateness.py`). It now asks for SCHED_FIFO (`--rt-priority`, default 10:
  5 of 5 done, 0 ms late, in the same run), and a setpoint half a sample late stops the trial,
  a rule the ground station applies to the record too (docs/onboard-players.md, "Lateness");
  sitl-mock can run at SCHED_FIFO as PX4's POSIX build does (`--rt-priority`), and the two tests
  use it.
- sitl-mock applied a frame before its clock caught up with a late wake-up, so a setpoint acted
  at plant instants that passed before it arrived; the companion handed the vehicle to Hold
  right after the last setpoint, so the last sample was never flown.

The real-time fly-equals-simulate tests (`tests/onboard/test_fly_equals_simulate.py`: the px4
companion and the ArduPilot Lua player) failed once in a suite run on 2026-12-18 (load 3-5):
"4 invalid trials in a row (... reason 8 (missed a sample deadline))". Not today's code: beside
one busy loop, runs alternated, the px4 test stopped 7 of 12 trials late on the new code and 2
of 6 on ff506ff, and none alone at load 2-3. Each late sample came after a `select` asked to
wait 50 ms that returned 53-69 ms later, with no datagram waking it though the mock (at a higher
SCHED_FIFO priority) sends one about every 8 ms; a bare SCHED_FIFO script sleeping 10 ms in a
loop overslept by 50-100 ms 4-14 times in 20 s at load 3.2-3.8 and never by more than 0.2 ms at
load 1.5-2.4: the whole virtual machine pauses, which no priority inside it prevents. The
player's rule is right (in such a pause the vehicle really flew the previous heading for more
than half a sample, so the trial is flown again), and the tests now allow up to 20 late
trials (`trial_retries: 20`), check that every invalid trial was invalid for lateness only,
and still ask for two valid trials equal to simulate within their own timing error. Seen twice
and not understood: a run that failed after the flight instead (once `trial_arrivals` gave
None for a valid trial 25 ms late); the test now keeps the mock's trace in its `tmp_path` so
the next one can be read.
"""


DETERMINISM = """## Determinism: the same lockstep flight twice, beside a busy core

Issue 15 item 5. `tests/reliability/test_determinism.py` flies `tests/data/short.yaml` twice in
lockstep (stream transport) beside a `python3 -c 'while True: pass'` and compares every trial
array byte for byte, the decisions and `state.npz`: loss-free, 3 trials of the ideal vehicle
(`test_two_lockstep_flights_under_load_are_byte_identical`), and through sitl-mock's `--loss
0.05 --seed 1`, a takeoff and 2 trials of px4
(`test_two_lossy_lockstep_flights_under_load_are_byte_identical[px4]`; the ideal vehicle's
case is below).

- Under loss it did not hold, for a reason in the mock: sitl-mock drew each packet's fate as
  the next number of one random stream per direction, and the packets timed by the wall clock
  (its heartbeats, the ground's heartbeats, the ground's retries) took draws too, so one
  heartbeat more or less moved every later draw and which setpoint or report was lost followed
  the load. On that mock the px4 test failed (`0000.npz: vehicle_time_ms differs`: trial 0
  started at 25.4 s of vehicle time in one flight, 25.8 s in the other), its first version
  (3 trials of the ideal vehicle) failed 2 runs of 2 the same way, and `python
  benchmarks/lossy_determinism.py --autopilot px4 --trials 2` (the px4 test's flight) gave 0
  pairs the same of 2 (in each, one flight ended at 61.1 s of vehicle time, the other at
  61.5 s).
- Now (`sitl_mock/loss.py`) a packet's draw is a seeded hash of what the packet is: its message
  id; its fields but those stamped from the ground's clock or counting its sends (its
  `time_boot_ms`/`time_usec`, a TIMESYNC's `ts1`, a PING's `seq`, their echoes in the answers);
  the vehicle time it is about (its own stamp when it carries one on the vehicle clock, as the
  reports and a setpoint naming its step do, else the vehicle time at which it is sent or
  handled); the vehicle's boot; and which copy of it this is, so a packet sent again has a
  draw of its own and copies of other packets do not move it. In lockstep everything timed by
  the vehicle clock is then lost or kept alike in every run. The rate is what `--loss` says:
  within 0.025 of 0.05, 0.2 and 0.4 over 10 000 packets, distinct ones and copies of one
  (`test_the_loss_rate_is_what_loss_says`); `--loss` and `--seed` mean what they meant
  (docs/sitl-mock.md).
- With it, `python benchmarks/lossy_determinism.py --autopilot px4 --trials 2` gave 2 pairs the
  same of 2, alternated with the 2 on the old mock above (2026-12-18 01:19-01:39 UTC, 1-min
  load 21-29: the shared 2-core Xeon, 24 GiB, with other engineers' test runs), and the px4
  test passed 2 runs of 2 (01:44-01:52 UTC, load 17-21).
- What made lossy lockstep runs differ after that was in the ground station: decisions of the
  lockstep rest and takeoff that took the wall clock as an input. The ideal vehicle's case
  failed 1 of the 2 runs that flew at load 22-24 (`0001.npz: response_deg differs`: trial 1
  started at 53.4 s of vehicle time in one flight, 53.3 s in the other) and was marked
  `load_sensitive`. To find the causes without a loaded machine, `python
  benchmarks/lossy_determinism.py --stall N` (and `tests/reliability/stalls.py`) pauses the
  ground station at points drawn from seed N: its reader thread before 1 % of the messages it
  parses and its flying thread before 0.5 % of its queue reads (up to 50 ms each), and half
  the trials up to 1.5 s after their rest. Each flight of a pair gets other pauses. Two
  causes showed up in pairs that differed:
  - A trial of the ideal vehicle began with one more rest step when more than 0.5 s of wall
    time had passed since the rest's last setpoint, in case OFFBOARD had lapsed. In lockstep
    the vehicle's setpoint timeout counts its own steps, and no step is made between the rest
    and the trial, so now only a heartbeat that shows another mode triggers that step
    (`OffboardStream._offboard_may_have_lapsed`).
  - A rest step whose report was lost counted in one flight and not in the other. A clock
    probe's answer, sent whenever the wall clock decided to ask, carries the same vehicle
    time and brought the step's heading in one flight, while the other judged the step
    without it ("a lost report neither counts nor breaks the run"). So the rests ended a step
    apart. Now the lockstep rest judges each step it made, in order, by that step's own
    reports, and asks again for a lost one (REQUEST_MESSAGE, p2 = its `time_boot_ms`), as the
    px4/ardupilot rest already did for its step-start report (`_rest_reports_again`).
  - `test_two_lossy_lockstep_flights_with_the_ground_stalled_are_byte_identical` (in
    tests/reliability/test_determinism.py) flies the ideal lossy pair with the second flight
    stalled and every trial in it started 0.6-1.2 s after its rest. It failed on main
    (a2cecba) and passes now.
  - `python benchmarks/lossy_determinism.py --autopilot ideal --trials 2 --pairs 3 --stall 1`,
    main (with this benchmark copied in) and this code run one after the other, 2026-12-18
    04:21-04:24 UTC, 1-min load 7.5-9.9: **0 of 3 pairs the same on main**. In each pair one
    flight ended at 59.4 s of vehicle time and the other at 59.5-59.7 s. **3 of 3 now**, every
    flight ending at 55.6 s: the rests end sooner, because a lost report asked for again now
    counts towards settling.
- Two more wall-clock inputs were taken out, though no pair was seen to differ by them:
  - `vehicle.rest_timeout_s` counts vehicle time in lockstep (the steps the rest made), with a
    wall-clock guard 10 times longer that only ends a rest that hangs without steps
    (`REST_WALL_GUARD_FACTOR`, gcs_ilc/link/real_stream.py). Counted in wall seconds, at 20 %
    loss and load 21 one flight of a pair (`python benchmarks/lossy_determinism.py --autopilot
    px4 --loss 0.2 --seed 3 --trials 2`) stopped with `rest_at 0.000 deg: not settled within
    120 s` after 257 s of wall time, while the other finished in 128 s.
  - The lockstep takeoff ends at the step where a HEARTBEAT asked for (REQUEST_MESSAGE id 0,
    after a PING that fences off older ones) shows Hold. Before, it ended when the 1 Hz
    heartbeat showed Hold, and when the switch's own heartbeat was lost, the climb stepped on
    for up to a wall second. PX4 and ArduPilot both answer that request (docs/autopilots.md,
    "HEARTBEAT on request"). sitl-mock's ideal vehicle answers it with the wrong arming flags,
    so it is not asked there.
- Still timed by the wall clock, and shown not to change what is recorded:
  - The lockstep window's size comes from measured round trips (`_lockstep_window`), and in a
    rest it also depends on whether the last heartbeat showed the vehicle following. Every
    windowed setpoint names its step, the vehicle steps strictly in order and drops a copy of
    a step it already made, and a rest never sends a setpoint past the earliest step it can
    end at. So the vehicle makes the same steps on the same setpoints whatever the size. Each
    report's loss draw depends only on what it is and its vehicle time, and a lost one is asked
    for again as it was. The size changes only when setpoints are sent, and it is in the
    trial's `link` statistics, not in its arrays or decisions.
  - A mode the vehicle changes by itself in the middle of a lockstep rest or trial is still
    read from the 1 Hz heartbeat, at a step that depends on the load. In lockstep only a
    takeover can cause such a change (the setpoint timeouts count steps), and a takeover ends
    the campaign.
- With these changes the ideal vehicle's case is no longer marked `load_sensitive`.
  `GCS_ILC_LOAD_SENSITIVE=1 python -m pytest
  "tests/reliability/test_determinism.py::test_two_lossy_lockstep_flights_under_load_are_byte_identical[ideal]"`
  (the test spins its own busy loop) ran 5 times in a row beside one more `python3 -c 'while 1:
  pass'`, 04:11-04:20 UTC, on the shared 2-core Xeon (24 GiB) with other engineers' runs, 1-min
  load 9.2-17.3 at the starts and ends: **5 of 5 passed** (82, 99, 143, 58 and 27 s). It was not
  rerun at load 22-24, where it had failed. The stalled pair above is the harder case.
"""


def _transfer(doc) -> list[str]:
    """The mission transfer at 20 % loss, old code against new (``reliability.py transfer``)."""
    import statistics

    runs = doc["runs"]
    out = [
        "## Mission transfer at 20 % loss, old against new",
        "",
        f"Command: `{doc['command']}` (OLD_TREE: the old commit's files with a `COMMIT` file "
        f"naming it). Machine: {doc['machine']}.",
        "",
        "The quick matrix's `loss 20% [upload` cell (ideal vehicle, 3 trials of the default "
        "mission, 251 items uploaded and downloaded again per trial), flown with the old code "
        "and with the new side by side, in turns, per seed of the mock's loss. Per trial: the "
        "mission upload and its verifying download (s), items sent again, transfers started "
        "again, the retry the transfer ended on (`upload_retry_s`, from the answer times "
        "measured), and the time spent waiting for answers that did not come before sending "
        "again (`upload_retry_wait_s`, `verify_retry_wait_s`; recorded by the new code only).",
        "",
        *([doc["note"], ""] if doc.get("note") else []),
        "| side | code (load) | seed | result | wall s | upload s | verify s | items sent again "
        "| restarts | retry ms | upload waiting out retries s | verify waiting out retries s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def col(r, key, fmt):
        return ", ".join(fmt(t[key]) for t in r.get("transfer", []) if key in t)

    for r in runs:
        result = "stopped: " + r["reason"].replace("|", "/") if r["rc"] else "completed"
        out.append(
            f"| {r['side']} | {r['code']} ({r.get('load_1min', 0):.0f}) | {r['seed']} | "
            f"{result} | {r['wall_s']:.0f} | {col(r, 'upload_s', lambda v: f'{v:.1f}')} | "
            f"{col(r, 'verify_s', lambda v: f'{v:.1f}')} | "
            f"{col(r, 'upload_resent', str)} | {col(r, 'upload_restarts', str)} | "
            f"{col(r, 'upload_retry_s', lambda v: f'{1000 * v:.0f}')} | "
            f"{col(r, 'upload_retry_wait_s', lambda v: f'{v:.1f}') or '-'} | "
            f"{col(r, 'verify_retry_wait_s', lambda v: f'{v:.1f}') or '-'} |"
        )
    out.append("")
    summary = []
    for side in ("old", "new"):
        trials = [t for r in runs if r["side"] == side for t in r.get("transfer", [])]
        if not trials:
            continue
        up = [t.get("upload_s", 0.0) for t in trials]
        ver = [t.get("verify_s", 0.0) for t in trials]
        summary.append(
            f"{side}: {len(trials)} trials, upload median {statistics.median(up):.1f} s "
            f"(max {max(up):.1f}), verify median {statistics.median(ver):.1f} s "
            f"(max {max(ver):.1f}), items sent again median "
            f"{statistics.median(t.get('upload_resent', 0) for t in trials):.0f}, "
            f"restarts {sum(t.get('upload_restarts', 0) for t in trials)}"
        )
    waited = [t for r in runs for t in r.get("transfer", []) if "upload_retry_wait_s" in t]
    if waited:
        busy = sum(t["upload_s"] + t["verify_s"] for t in waited)
        wait = sum(t["upload_retry_wait_s"] + t.get("verify_retry_wait_s", 0.0) for t in waited)
        resent = sorted(t.get("upload_resent", 0) for t in waited)
        loss = doc.get("loss", 0.2)
        summary.append(
            f"where the time goes ({len(waited)} trials of the new code): "
            f"{wait / busy:.0%} of upload + verify ({wait:.0f} of {busy:.0f} s) was spent "
            "waiting for answers that did not come, then sending again; an upload sent "
            f"{resent[len(resent) // 2] / 251:.2f} items again per item (median), where a "
            f"loss of {loss:.0%} each way makes {1 / (1 - loss) ** 2 - 1:.2f} failed tries per "
            "exchange (an item up and the next request back both have to arrive)"
        )
    spread, spread_sums = [], []
    for side in ("old", "new"):
        for seed in sorted({r["seed"] for r in runs}):
            sums = [
                sum(t.get("upload_s", 0.0) + t.get("verify_s", 0.0) for t in r["transfer"])
                for r in runs
                if r["side"] == side and r["seed"] == seed and r.get("transfer")
            ]
            spread_sums.append(sums)
            if len(sums) > 1:
                spread.append(f"{side} seed {seed}: " + " / ".join(f"{v:.1f}" for v in sums) + " s")
    if spread:
        summary.append(
            "upload + verify over a cell's 3 trials, run by run (the same code and seed): "
            + "; ".join(spread)
        )
    out += ["- " + line for line in summary]
    retries = [
        t["upload_retry_s"] for r in runs for t in r.get("transfer", []) if "upload_retry_s" in t
    ]
    if retries:
        restarts = sum(t.get("upload_restarts", 0) for r in runs for t in r.get("transfer", []))
        ratios = [max(v) / min(v) for v in spread_sums if len(v) > 1 and min(v) > 0]
        text = (
            "Why the transfer at 20 % is not faster: the mission protocol moves one item per "
            "exchange, and a lost item or request is seen only as silence, so every failed try "
            "waits one retry before the item goes again. The retry is sized from the answers "
            f"measured ({1000 * min(retries):.0f}-{1000 * max(retries):.0f} ms here, longer "
            "under more load, where the answers themselves come late). The old code's 50.6 s "
            "against the new code's 56.9 s for a cell's transfers (1.12x; one pair at load 17, "
            "d95c321 against 952a3a0, in the notes above) is no more than two runs of one code "
            "and seed differ here" + (f" (up to {max(ratios):.2f}x)." if ratios else ".")
        )
        if restarts == 0:
            text += (
                " In none of these trials did a transfer start again, so both codes took the "
                "same path; the case the new code bounds (a vehicle that dropped the transfer "
                "and whose answer saying so was lost) is `tests/reliability/test_upload_stall.py`."
            )
        out += ["", text]
    return out + [""]


def render_markdown(parts: dict) -> str:
    out = [HEAD, NOTES, DETERMINISM]
    for name, fn in (("matrix", _matrix), ("kill", _kill), ("soak", _soak)):
        if parts.get(name):
            out += fn(parts[name])
        else:
            out += [
                f"## {name}",
                "",
                f"Not run yet: `python benchmarks/reliability.py {name}`.",
                "",
            ]
        if name == "matrix" and parts.get("matrix-before"):
            out += _matrix(parts["matrix-before"], "Fault matrix on main, before the fixes")
        if name == "matrix" and parts.get("transfer"):
            out += _transfer(parts["transfer"])
    return "\n".join(out).rstrip() + "\n"
