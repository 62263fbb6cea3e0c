#!/usr/bin/env python3
"""Soak with faults: does a long bench session lose anything it should not?

Runs, each in its own process, the emulator in real time (``ecu-emulator
--serve-remote`` on a fixed 127.0.0.1 port), a bench (a ``BenchClient`` on a
reconnecting remote bus that sets the operating point and pings the ECU once a
second) and a recorder (``bench-tool record`` to BLF). This process watches
the bus with its own independent client and injects faults on a seeded
schedule, one at a time, each followed by its recovery:

- ``bench_kill``: SIGKILL of the bench, restarted;
- ``emulator_restart``: SIGTERM of the emulator, restarted on the same port;
- ``garbage``: a burst of 500 frames with random ids and payloads;
- ``heartbeat_gap``: the bench stops its heartbeat for 1.5 s (the ECU falls
  back to its safe state);
- ``flood``: 10,000 frames/s of an unknown id for 2 s;
- ``recorder_kill``: SIGKILL of the recorder, restarted on a new file.

A fault's window runs from its start to 1 s after its recovery (the first
acknowledged ping after it). Counted: frames lost outside the windows (gaps
in the ECU's E2E alive counters seen by the watcher), pings left
unacknowledged outside the windows, crashes (a process that ends unasked),
recording gaps (more than 1 s without frames in a recording, outside the
windows), peak RSS per process (``VmHWM``), faults not recovered within 60 s.

    scripts/bench_soak.py --minutes M [--out FILE.json] [--seed S] [--port P]

Exit codes: 0 nothing lost, 1 something lost / crashed / not recovered, 2 usage.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_tool.client import BenchClient, BenchError, find_dbc  # noqa: E402
from bench_tool.reconnect import ReconnectingBus  # noqa: E402

FAULTS = ("bench_kill", "emulator_restart", "garbage", "heartbeat_gap", "flood", "recorder_kill")
OP = dict(n_engine_rpm=6000.0, t_inj_us=4500.0, u_supply_V=13.5, p_gas_bar=8.0, T_coil_degC=20.0)
RECOVERY_TIMEOUT_S = 60.0
WINDOW_AFTER_S = 1.0
FAULT_SPACING_S = (5.0, 12.0)     # quiet time between a recovery and the next fault


# ------------------------------------------------------------------ the bench worker

def bench_worker(url: str) -> int:
    """The bench process: operating point, a ping a second, one JSON line per ping;
    SIGUSR1 = stop the heartbeat for 1.5 s."""
    bus = ReconnectingBus(lambda: can.Bus(interface="remote", channel=url))
    client = BenchClient(bus, response_timeout_s=1.5)
    bus.on_reconnect = lambda: client.resync("bus reconnected")
    gap = threading.Event()
    signal.signal(signal.SIGUSR1, lambda *_: gap.set())
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    op_set = False
    while not stop.is_set():
        if gap.is_set():
            client.stop_heartbeat()
            time.sleep(1.5)
            client.start_heartbeat()
            gap.clear()
            print(json.dumps({"ev": "heartbeat_resumed", "t": time.time()}), flush=True)
        t = time.time()
        try:
            if not op_set:
                client.set_operating_point(**OP)
                op_set = True
            ack = client.ping()
            ok, why = ack.result == "accepted", ack.result
        except BenchError as exc:
            ok, why = False, str(exc)[:120]
        print(json.dumps({"ev": "ping", "t": t, "ok": ok, "why": why}), flush=True)
        stop.wait(max(0.0, 1.0 - (time.time() - t)))
    client.close()
    bus.shutdown()
    return 0


# ------------------------------------------------------------------ processes

class Proc:
    """A child process with its stdout read by a thread into ``on_line``."""

    def __init__(self, name: str, argv: list[str], on_line=None, log=None):
        self.name = name
        self.argv = argv
        self.on_line = on_line
        self.log = log
        self.expected_exit = False
        self.peak_rss_kb = 0
        self.start()

    def start(self) -> None:
        self.expected_exit = False
        self.proc = subprocess.Popen(self.argv, cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=self.log or subprocess.DEVNULL, text=True)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if self.on_line is not None:
                self.on_line(line)

    def sample_rss(self) -> None:
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    self.peak_rss_kb = max(self.peak_rss_kb, int(line.split()[1]))
        except OSError:
            pass

    def signal(self, sig: int, wait_s: float = 20.0) -> None:
        self.sample_rss()
        self.expected_exit = True
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.thread.join(timeout=5)


def _send_quietly(bus: can.BusABC, frame_id: int, data: bytes) -> None:
    try:
        bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    except (can.CanError, OSError):
        pass    # the server dropped the injector: that burst is shorter


def _has_frames(path: Path) -> bool:
    """A BLF recording with at least one container synced (more than its 144-byte header)."""
    try:
        return path.stat().st_size > 144
    except OSError:
        return False


# ------------------------------------------------------------------ the watcher

@dataclass
class Watch:
    """The independent observer's counts (ECU frames, E2E counter gaps with their times)."""

    frames: int = 0
    gaps: list = field(default_factory=list)      # (time, frames missing)
    silences: list = field(default_factory=list)  # (time the silence ended, length [s])


def watch(url: str, ecu_ids: set[int], stop: threading.Event, out: Watch) -> None:
    bus = ReconnectingBus(lambda: can.Bus(interface="remote", channel=url))
    last: dict[int, int] = {}
    last_t = time.time()
    bus.on_reconnect = last.clear           # a new emulator starts its counters anew
    try:
        while not stop.is_set():
            msg = bus.recv(timeout=0.2)
            now = time.time()
            if msg is None or msg.arbitration_id not in ecu_ids or len(msg.data) != 8:
                continue
            if now - last_t > 1.0:
                # a silence (a restart, or a stall): a gap of 15 or more frames of
                # one id would hide in the 4-bit counter, so it is counted apart
                out.silences.append((now, now - last_t))
                last.clear()
            last_t = now
            counter = msg.data[1] & 0x0F
            prev = last.get(msg.arbitration_id)
            last[msg.arbitration_id] = counter
            out.frames += 1
            if prev is not None:
                missing = (counter - prev) % 15 - 1
                if missing > 0:
                    out.gaps.append((now, missing))
    finally:
        bus.shutdown()


# ------------------------------------------------------------------ the soak

@dataclass
class FaultRecord:
    kind: str
    t_start: float
    t_recovered: float | None = None

    @property
    def recovery_s(self) -> float | None:
        return None if self.t_recovered is None else self.t_recovered - self.t_start


class Soak:
    def __init__(self, minutes: float, seed: int, port: int, work: Path):
        self.minutes, self.seed, self.port, self.work = minutes, seed, port, work
        self.url = f"ws://127.0.0.1:{port}/"
        self.rng = random.Random(seed)
        self.pings: list[tuple[float, bool, str]] = []
        self.faults: list[FaultRecord] = []
        self.crashes: list[str] = []
        self.recordings: list[Path] = []
        self.stop = threading.Event()
        self.watch = Watch()
        self.log = open(work / "children.log", "a")
        db = cantools.database.load_file(str(find_dbc()))
        self.ecu_ids = {m.frame_id for m in db.messages if "ECU" in m.senders}
        self.peak_rss_kb: dict[str, int] = {}

    # children
    def start_emulator(self) -> Proc:
        started = threading.Event()
        proc = Proc("emulator", [sys.executable, "-m", "ecu_emulator.cli", "--interface", "virtual",
                                 "--channel", f"soak-{os.getpid()}",
                                 "--serve-remote", f"127.0.0.1:{self.port}", "--log-level", "warning"],
                    on_line=lambda line: started.set() if "serving" in line else None, log=self.log)
        if not started.wait(120):
            raise RuntimeError("the emulator did not start")
        return proc

    def on_bench_line(self, line: str) -> None:
        try:
            ev = json.loads(line)
        except ValueError:
            return
        if ev.get("ev") == "ping":
            self.pings.append((ev["t"], ev["ok"], ev.get("why", "")))

    def start_bench(self) -> Proc:
        return Proc("bench", [sys.executable, __file__, "--worker-bench", self.url],
                    on_line=self.on_bench_line, log=self.log)

    def start_recorder(self) -> Proc:
        path = self.work / f"rec_{len(self.recordings):03d}.blf"
        self.recordings.append(path)
        return Proc("recorder", [sys.executable, "-m", "bench_tool.cli", "record", str(path),
                                 "-i", "remote", "-c", self.url], log=self.log)

    # faults
    def inject(self, kind: str) -> None:
        if kind == "bench_kill":
            self.bench.signal(signal.SIGKILL)
            self.bench.start()
        elif kind == "emulator_restart":
            self.emulator.signal(signal.SIGTERM)
            self.note_peak(self.emulator)
            if self.emulator.proc.returncode != 0:
                self.crashes.append(f"emulator exit {self.emulator.proc.returncode} on SIGTERM")
            self.emulator = self.start_emulator()
        elif kind == "garbage":
            with self._injector() as bus:
                for _ in range(500):
                    data = bytes(self.rng.randrange(256) for _ in range(self.rng.randrange(9)))
                    _send_quietly(bus, self.rng.randrange(0x800), data)
        elif kind == "heartbeat_gap":
            self.bench.proc.send_signal(signal.SIGUSR1)
            time.sleep(2.0)
        elif kind == "flood":
            with self._injector() as bus:
                t0 = time.monotonic()
                for i in range(20_000):     # 10,000 frames/s for 2 s, paced in 10 ms slices
                    _send_quietly(bus, 0x7FE, bytes(8))
                    if i % 100 == 99:
                        wait = t0 + (i + 1) / 10_000 - time.monotonic()
                        if wait > 0:
                            time.sleep(wait)
        elif kind == "recorder_kill":
            self.recorder.signal(signal.SIGKILL)
            self.note_peak(self.recorder)
            self.recorder = self.start_recorder()

    def _injector(self) -> can.BusABC:
        """A connection for one burst, closed after it: an idle connection that
        never reads would make the server queue every frame for it."""
        return can.Bus(interface="remote", channel=self.url)

    def wait_recovered(self, since: float, kind: str = "") -> float | None:
        """When the bench got an acknowledged ping sent after ``since`` (and, after
        a recorder kill, the new recording has frames on disk); None after the time-out."""
        deadline = time.time() + RECOVERY_TIMEOUT_S
        while time.time() < deadline:
            recording = kind != "recorder_kill" or _has_frames(self.recordings[-1])
            if recording and any(t > since and ok for t, ok, _ in self.pings[-5:]):
                return time.time()
            self.check_children()
            time.sleep(0.2)
        return None

    def note_peak(self, p: Proc) -> None:
        p.sample_rss()
        self.peak_rss_kb[p.name] = max(self.peak_rss_kb.get(p.name, 0), p.peak_rss_kb)

    def check_children(self) -> None:
        for p in (self.emulator, self.bench, self.recorder):
            self.note_peak(p)
            if p.proc.poll() is not None and not p.expected_exit:
                self.crashes.append(f"{p.name} ended unasked (exit {p.proc.returncode})")
                p.expected_exit = True
                p.start()

    def run(self) -> dict:
        """The whole soak; the children are stopped however it ends."""
        try:
            return self._run()
        finally:
            self.stop.set()
            for p in ("recorder", "bench", "emulator"):
                proc = getattr(self, p, None)
                if proc is not None and proc.proc.poll() is None:
                    proc.signal(signal.SIGKILL)

    def _run(self) -> dict:
        t_begin = time.time()
        self.emulator = self.start_emulator()
        self.watcher = threading.Thread(target=watch, args=(self.url, self.ecu_ids, self.stop, self.watch),
                                        daemon=True)
        self.watcher.start()
        self.bench = self.start_bench()
        self.recorder = self.start_recorder()
        end = t_begin + self.minutes * 60.0
        warm = self.wait_recovered(t_begin)
        if warm is None:
            raise RuntimeError("the bench never got an answer from the emulator")
        t_clean = warm + 2.0            # losses are counted from here (start-up excluded)
        kinds = list(FAULTS)
        self.rng.shuffle(kinds)
        next_fault = time.time() + self.rng.uniform(FAULT_SPACING_S[0], FAULT_SPACING_S[1])
        i = 0
        while time.time() < end - 10:
            self.check_children()
            if time.time() >= next_fault:
                kind = kinds[i % len(kinds)]
                i += 1
                rec = FaultRecord(kind, time.time())
                print(f"  {time.strftime('%H:%M:%S')} fault {kind}", flush=True)
                self.inject(kind)
                rec.t_recovered = self.wait_recovered(time.time(), kind)
                self.faults.append(rec)
                if i % len(kinds) == 0:
                    self.rng.shuffle(kinds)
                next_fault = time.time() + self.rng.uniform(FAULT_SPACING_S[0], FAULT_SPACING_S[1])
            time.sleep(0.2)
        while time.time() < end:
            self.check_children()
            time.sleep(0.2)
        t_end = time.time()
        self.check_children()
        for p in (self.recorder, self.bench, self.emulator):
            p.signal(signal.SIGTERM)
            if p.proc.returncode not in (0, -signal.SIGTERM):
                self.crashes.append(f"{p.name} exit {p.proc.returncode} on SIGTERM at the end")
        self.stop.set()
        self.watcher.join(timeout=5)
        return self.summary(t_begin, t_clean, t_end)

    def in_window(self, t: float) -> bool:
        for f in self.faults:
            end = (f.t_recovered or float("inf")) + WINDOW_AFTER_S
            if f.t_start - 0.2 <= t <= end:
                return True
        return False

    def recording_gaps(self, t_clean: float) -> tuple[int, int, list]:
        from bench_tool.recording import RecordingError, read_recording
        frames = 0
        gaps = []
        for path in self.recordings:
            try:
                rec = read_recording(path)
            except RecordingError as exc:
                gaps.append({"file": path.name, "error": str(exc)})
                continue
            frames += len(rec.frames)
            stamps = [m.timestamp for m in rec.frames]
            for a, b in zip(stamps, stamps[1:]):
                if b - a > 1.0 and a > t_clean and not (self.in_window(a) or self.in_window(b)):
                    gaps.append({"file": path.name, "t": a, "gap_s": round(b - a, 3)})
        return frames, len(self.recordings), gaps

    def summary(self, t_begin: float, t_clean: float, t_end: float) -> dict:
        lost_out = sum(n for t, n in self.watch.gaps if t > t_clean and not self.in_window(t))
        lost_in = sum(n for t, n in self.watch.gaps if t > t_clean and self.in_window(t))
        silences = [round(d, 2) for t, d in self.watch.silences
                    if t > t_clean and not (self.in_window(t) or self.in_window(t - d))]
        unacked = [(t, why) for t, ok, why in self.pings if not ok and t > t_clean and not self.in_window(t)]
        rec_frames, n_rec, rec_gaps = self.recording_gaps(t_clean)
        return {
            "minutes": self.minutes, "seed": self.seed, "wall_s": round(t_end - t_begin, 1),
            "ecu_frames_seen": self.watch.frames,
            "frames_lost_outside_faults": lost_out, "frames_lost_inside_faults": lost_in,
            "ecu_silences_over_1s_outside_faults": silences,
            "pings": len(self.pings), "pings_unacknowledged_outside_faults": len(unacked),
            "unacknowledged_samples": unacked[:10],
            "crashes": self.crashes,
            "faults": [{"kind": f.kind, "recovered": f.t_recovered is not None,
                        "recovery_s": None if f.recovery_s is None else round(f.recovery_s, 2)}
                       for f in self.faults],
            "faults_not_recovered": sum(f.t_recovered is None for f in self.faults),
            "recordings": n_rec, "recorded_frames": rec_frames, "recording_gaps": rec_gaps,
            "peak_rss_MiB": {k: round(v / 1024, 1) for k, v in self.peak_rss_kb.items()},
        }


def print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table
    table = Table(title=f"bench soak: {result['minutes']:g} min, seed {result['seed']}")
    table.add_column("measure")
    table.add_column("value", justify="right")
    by_kind: dict[str, list] = {}
    for f in result["faults"]:
        by_kind.setdefault(f["kind"], []).append(f)
    rows = [("ECU frames seen by the watcher", f"{result['ecu_frames_seen']:,}"),
            ("frames lost outside injected faults", str(result["frames_lost_outside_faults"])),
            ("frames lost inside injected faults", str(result["frames_lost_inside_faults"])),
            ("ECU silences > 1 s outside faults", str(len(result["ecu_silences_over_1s_outside_faults"]))),
            ("pings / unacknowledged outside faults",
             f"{result['pings']} / {result['pings_unacknowledged_outside_faults']}"),
            ("crashes", str(len(result["crashes"]))),
            ("faults injected / not recovered",
             f"{len(result['faults'])} / {result['faults_not_recovered']}")]
    for kind, fs in sorted(by_kind.items()):
        rec = [f["recovery_s"] for f in fs if f["recovery_s"] is not None]
        rows.append((f"  {kind}: count, max recovery",
                     f"{len(fs)}, {max(rec):.1f} s" if rec else f"{len(fs)}, -"))
    rows += [("recordings / frames recorded", f"{result['recordings']} / {result['recorded_frames']:,}"),
             ("recording gaps > 1 s outside faults", str(len(result["recording_gaps"])))]
    rows += [(f"peak RSS {k}", f"{v:.0f} MiB") for k, v in result["peak_rss_MiB"].items()]
    for r in rows:
        table.add_row(*r)
    Console(width=100).print(table)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--out", help="write the result as JSON")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--port", type=int, default=54790, help="the emulator's remote port on 127.0.0.1")
    ap.add_argument("--work-dir", help="where recordings and the children's log go (default: a temp dir)")
    ap.add_argument("--worker-bench", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker_bench:
        return bench_worker(args.worker_bench)
    if not args.minutes > 0.5:
        print("bench_soak: --minutes must be > 0.5", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, signal.default_int_handler)   # stop the children too
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="bench_soak_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"soak {args.minutes:g} min, seed {args.seed}, work dir {work}", flush=True)
    result = Soak(args.minutes, args.seed, args.port, work).run()
    result["work_dir"] = str(work)
    print_table(result)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    bad = (result["frames_lost_outside_faults"] or result["ecu_silences_over_1s_outside_faults"] or result["pings_unacknowledged_outside_faults"]
           or result["crashes"] or result["faults_not_recovered"] or result["recording_gaps"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
