#!/usr/bin/env python3
"""Prints the live rms of a running nanotrack set from its Zenoh bridge (issue 18).

    python3 tools/zenoh_rms.py [--instance NAME] [--connect tcp/127.0.0.1:7447]
                               [--seconds S] [--window S]

Subscribes to nanotrack/<instance>/telemetry (the decimated blocks of docs/zenoh.md:
little-endian, a 40-byte header, then 40-byte records seq, time_ns, error_um,
current_a, mode, flags) and, every --window seconds of sample time, prints the rms of
the tracking error (nm) and of the current (A) over the window, the mode, and the
samples missing between blocks. Needs only the `eclipse-zenoh` package
(pip install eclipse-zenoh). --json prints one JSON object a line instead.
"""

import argparse
import json
import math
import signal
import struct
import sys
import threading
import time

import zenoh

HEADER = struct.Struct("<4sHHHHIIIdQ")
RECORD = struct.Struct("<QQddII")
MODES = {0: "off", 1: "identify", 2: "analyze", 3: "track", 4: "track-peaks"}


def decode(payload):
    """The block's (sample rate, decimation, records) or a ValueError naming what is wrong."""
    if len(payload) < HEADER.size:
        raise ValueError(f"block of {len(payload)} bytes: too short")
    magic, version, header_len, record_len, _, count, decimation, _, fs_hz, _ = HEADER.unpack_from(payload)
    if magic != b"NTZT" or version != 1 or header_len != HEADER.size or record_len != RECORD.size:
        raise ValueError(f"not a version-1 NTZT block: {magic!r} v{version}")
    if len(payload) < HEADER.size + count * RECORD.size:
        raise ValueError(f"block of {len(payload)} bytes for {count} records: too short")
    records = [RECORD.unpack_from(payload, HEADER.size + k * RECORD.size) for k in range(count)]
    return fs_hz, decimation, records


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instance", default="nanotrack")
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (wall clock)")
    parser.add_argument("--window", type=float, default=1.0, help="rms window (s of sample time)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    state = {"sum_e2": 0.0, "sum_i2": 0.0, "n": 0, "start": None, "last": None, "missing": 0,
             "mode": None, "printed": 0}

    def report(end_seq, fs_hz):
        n = state["n"]
        rms_nm = math.sqrt(state["sum_e2"] / n) * 1e3
        rms_a = math.sqrt(state["sum_i2"] / n)
        line = {"instance": args.instance, "first_seq": state["start"], "last_seq": end_seq,
                "seconds": (end_seq - state["start"]) / fs_hz, "samples": n,
                "rms_nm": rms_nm, "current_rms_a": rms_a, "mode": MODES.get(state["mode"], state["mode"]),
                "missing": state["missing"]}
        if args.json:
            print(json.dumps(line), flush=True)
        else:
            print(f"{args.instance}: samples {state['start']}-{end_seq} ({line['seconds']:.2f} s) "
                  f"mode {line['mode']}: error {rms_nm:.2f} nm rms, current {rms_a:.4f} A rms, "
                  f"{state['missing']} decimated samples missing", flush=True)
        state["printed"] += 1
        state.update(sum_e2=0.0, sum_i2=0.0, n=0, start=None, missing=0)

    def on_block(sample):
        try:
            fs_hz, decimation, records = decode(bytes(sample.payload.to_bytes()))
        except ValueError as e:
            print(f"zenoh_rms: {e}", file=sys.stderr)
            return
        with lock:
            for seq, _time_ns, error_um, current_a, mode, _flags in records:
                if state["last"] is not None and seq > state["last"] + decimation:
                    state["missing"] += (seq - state["last"]) // decimation - 1
                if state["mode"] is not None and mode != state["mode"] and state["n"] > 0:
                    report(state["last"], fs_hz)
                state["last"], state["mode"] = seq, mode
                if state["start"] is None:
                    state["start"] = seq
                state["sum_e2"] += error_um * error_um
                state["sum_i2"] += current_a * current_a
                state["n"] += 1
                if (seq - state["start"]) / fs_hz >= args.window:
                    report(seq, fs_hz)

    session = zenoh.open(conf)
    subscriber = session.declare_subscriber(f"nanotrack/{args.instance}/telemetry", on_block)
    # SIGINT and SIGTERM end the wait, not the close: a KeyboardInterrupt raised
    # inside session.close() left a traceback instead of a clean exit.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    started = time.monotonic()
    while not stop.wait(0.1):
        if args.seconds is not None and time.monotonic() - started >= args.seconds:
            break
    subscriber.undeclare()
    session.close()
    return 0 if state["printed"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
