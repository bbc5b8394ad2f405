#!/usr/bin/env python3
"""Reads a nanotrack MCAP recording with Python's `mcap` package alone (no code of this
project), decodes every channel from the schemas the file carries, and checks it.

    python3 tools/mcap_readback.py REC.mcap [--npy SAME_RUN.npy] [--json]

Checks: every nanotrack channel is there; each sample block decodes by the layout its
schema describes (docs/recording.md); the telemetry, sensor and command channels carry the
same samples; sequence numbers rise; events and timing snapshots are JSON objects; every
HDR interval histogram decodes from its base64 HdrHistogram V2 deflate bytes (by hand here:
the cookie, zlib, the V2 header and the zig-zag LEB128 counts) to the total count and the
largest value its message states. With
--npy (an `analyzer record` NPY of the same run): the same sample count and, column by
column, the same values (seq, time_s, measurement_um, command_a, excitation_um, mode, flags).
Prints a summary (one JSON object with --json); exit 0 when every check holds, 1 otherwise,
2 when the file cannot be read.
"""

import argparse
import base64
import json
import struct
import sys
import zlib

from mcap.reader import make_reader

TYPES = {"u64": ("Q", 8), "u32": ("I", 4), "f64": ("d", 8)}
TOPICS = (
    "/nanotrack/telemetry",
    "/nanotrack/sensor",
    "/nanotrack/command",
    "/nanotrack/events",
    "/nanotrack/timing",
    "/nanotrack/timing/histograms",
)

# HdrHistogram's V2 encoding (HdrHistogram's "Histogram encoding" documentation; the Java,
# C, Python and Rust libraries write it alike). Big-endian throughout.
V2_COMPRESSED_COOKIE = 0x1C849314
V2_COOKIE = 0x1C849313


def decode_hdr_v2_deflate(b64):
    """A base64 V2 deflate histogram (an hlog line's last column) as (header, counts):
    counts is a list of (bucket index, count) of the non-empty buckets."""
    data = base64.b64decode(b64, validate=True)
    cookie, compressed_len = struct.unpack_from(">II", data, 0)
    if cookie != V2_COMPRESSED_COOKIE:
        raise ValueError(f"cookie {cookie:#x} is not V2 deflate ({V2_COMPRESSED_COOKIE:#x})")
    payload = zlib.decompress(data[8:8 + compressed_len])
    (cookie, counts_len, offset, sigfig, lowest, highest,
     ratio) = struct.unpack_from(">IIiIqqd", payload, 0)
    if cookie != V2_COOKIE:
        raise ValueError(f"inner cookie {cookie:#x} is not V2 ({V2_COOKIE:#x})")
    header = {"significant_figures": sigfig, "lowest": lowest, "highest": highest,
              "normalizing_offset": offset}
    counts, index, pos, end = [], 0, 40, 40 + counts_len
    while pos < end:
        # One LEB128 varint (at most 9 bytes, the ninth carries 8 bits), zig-zag decoded:
        # a negative value is a run of that many empty buckets.
        raw, shift = 0, 0
        for i in range(9):
            byte = payload[pos]
            pos += 1
            if i == 8:
                raw |= byte << 56
                break
            raw |= (byte & 0x7F) << shift
            shift += 7
            if byte & 0x80 == 0:
                break
        value = (raw >> 1) ^ -(raw & 1)
        if value < 0:
            index += -value
        else:
            if value > 0:
                counts.append((index, value))
            index += 1
    return header, counts


def hdr_highest_equivalent(index, header):
    """The highest value a bucket index stands for (what a histogram's max reports)."""
    sub_bucket_count = 1 << (2 * 10 ** header["significant_figures"] - 1).bit_length()
    half_magnitude = (sub_bucket_count // 2).bit_length() - 1
    unit_magnitude = header["lowest"].bit_length() - 1
    bucket = (index >> half_magnitude) - 1
    sub_bucket = (index & (sub_bucket_count // 2 - 1)) + sub_bucket_count // 2
    if bucket < 0:
        sub_bucket -= sub_bucket_count // 2
        bucket = 0
    lowest = sub_bucket << (bucket + unit_magnitude)
    return lowest + (1 << (bucket + unit_magnitude)) - 1


def block_decoder(schema_data):
    """A decoder of one block from the schema's JSON description of the layout."""
    layout = json.loads(schema_data)
    if layout.get("byte_order") != "little":
        raise ValueError(f"layout {layout.get('name')}: not little-endian")
    header = "<" + "".join(TYPES[t][0] for _, t in layout["header"])
    record = "<" + "".join(TYPES[t][0] for _, t in layout["record"])
    names = [n for n, _ in layout["record"]]
    header_len = struct.calcsize(header)
    record_len = struct.calcsize(record)
    if record_len != layout["record_size"]:
        raise ValueError(f"layout {layout['name']}: fields make {record_len} bytes, "
                         f"record_size says {layout['record_size']}")

    def decode(data):
        first_seq, count, size = struct.unpack_from(header, data, 0)
        if size != record_len or len(data) != header_len + count * size:
            raise ValueError(f"{layout['name']}: a block of {len(data)} bytes for "
                             f"{count} records of {size}")
        rows = [dict(zip(names, struct.unpack_from(record, data, header_len + i * size)))
                for i in range(count)]
        if rows and rows[0][names[0]] != first_seq:
            raise ValueError(f"{layout['name']}: first_seq {first_seq} but the first "
                             f"record is {rows[0][names[0]]}")
        return rows

    return decode


def read_npy(path):
    """An analyzer-record NPY (float64, C order, 2-D) as a list of rows, without numpy."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:6] != b"\x93NUMPY":
        raise ValueError(f"{path}: not an NPY file")
    major = data[6]
    if major == 1:
        (hlen,) = struct.unpack_from("<H", data, 8)
        start = 10
    else:
        (hlen,) = struct.unpack_from("<I", data, 8)
        start = 12
    header = data[start:start + hlen].decode("latin1")
    meta = eval(header, {"__builtins__": {}}, {"True": True, "False": False})  # noqa: S307
    if meta["descr"] not in ("<f8",) or meta["fortran_order"]:
        raise ValueError(f"{path}: {meta}: expected <f8, C order")
    rows, cols = meta["shape"]
    values = struct.unpack_from(f"<{rows * cols}d", data, start + hlen)
    return [values[r * cols:(r + 1) * cols] for r in range(rows)]


def check_histogram(h, log_time, problems):
    """Decodes one timing-histogram message; its summary (name, interval, times, the
    stated and the decoded count)."""
    where = f"histogram {h.get('name')} of interval {h.get('interval_seq')}"
    decoded = None
    if log_time != h["end_ns"]:
        problems.append(f"{where}: log time {log_time} is not the interval's end {h['end_ns']}")
    if h["encoding"] != "hdrhistogram-v2-deflate+base64":
        problems.append(f"{where}: encoding {h['encoding']}")
    elif h["too_large"]:
        if h["histogram"] is not None:
            problems.append(f"{where}: too_large but a histogram is there")
    else:
        header, counts = decode_hdr_v2_deflate(h["histogram"])
        decoded = sum(c for _, c in counts)
        if (header["significant_figures"], header["lowest"]) != (3, 1):
            problems.append(f"{where}: header {header}")
        if decoded != h["total_count"]:
            problems.append(f"{where}: decodes to {decoded} values, the message says "
                            f"{h['total_count']}")
        top = hdr_highest_equivalent(counts[-1][0], header) if counts else 0
        if top != h["max_ns"]:
            problems.append(f"{where}: decoded max {top} ns, the message says {h['max_ns']}")
    return {"name": h["name"], "interval_seq": h["interval_seq"], "start_ns": h["start_ns"],
            "end_ns": h["end_ns"], "total_count": h["total_count"], "decoded_count": decoded}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mcap")
    parser.add_argument("--npy")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    problems = []
    counts = {}
    blocks = {t: [] for t in TOPICS[:3]}
    events, timing, histograms = [], [], []
    settings = None
    try:
        with open(args.mcap, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            decoders = {}
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                if channel.message_encoding == "nanotrack.flat-le":
                    decoders[channel.topic] = block_decoder(schema.data)
            for schema, channel, message in reader.iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic in decoders:
                    rows = decoders[channel.topic](message.data)
                    if rows and message.log_time != rows[0].get("time_ns", message.log_time):
                        problems.append(f"{channel.topic}: log time {message.log_time} is not "
                                        f"the first sample's time {rows[0]['time_ns']}")
                    blocks[channel.topic].extend(rows)
                elif channel.topic == "/nanotrack/timing/histograms":
                    histograms.append(check_histogram(json.loads(message.data),
                                                      message.log_time, problems))
                elif channel.message_encoding == "json":
                    obj = json.loads(message.data)
                    (events if channel.topic == "/nanotrack/events" else timing).append(obj)
            for metadata in reader.iter_metadata():
                if metadata.name == "nanotrack.settings":
                    settings = dict(metadata.metadata)
            attachments = []
            for attachment in reader.iter_attachments():
                if attachment.media_type.startswith("text/plain; format=hdrhistogram"):
                    text = bytes(attachment.data).decode("ascii", "replace")
                    if "#[StartTime:" not in text and "#[BaseTime:" not in text:
                        problems.append(f"attachment {attachment.name}: not an HDR interval log")
                attachments.append(attachment.name)
    except (OSError, ValueError, KeyError, struct.error, zlib.error, IndexError) as e:
        print(f"mcap_readback: {args.mcap}: {e}", file=sys.stderr)
        return 2
    for topic in TOPICS:
        if topic not in {c.topic for c in summary.channels.values()}:
            problems.append(f"no channel {topic}")
    if settings is None:
        problems.append("no nanotrack.settings metadata")
    telemetry = blocks["/nanotrack/telemetry"]
    sensor = blocks["/nanotrack/sensor"]
    command = blocks["/nanotrack/command"]
    if not (len(telemetry) == len(sensor) == len(command)):
        problems.append(f"sample counts differ: telemetry {len(telemetry)}, sensor "
                        f"{len(sensor)}, command {len(command)}")
    for t, s, c in zip(telemetry, sensor, command):
        if not (t["seq"] == s["seq"] == c["answers_seq"]) or t["measurement_um"] != s[
                "distance_um"] or t["command_a"] != c["current_a"]:
            problems.append(f"seq {t['seq']}: the channels disagree")
            break
        if t["error_um"] != t["reference_um"] - t["measurement_um"]:
            problems.append(f"seq {t['seq']}: error_um is not reference_um - measurement_um")
            break
    if any(b["seq"] <= a["seq"] for a, b in zip(telemetry, telemetry[1:])):
        problems.append("telemetry seq does not rise")
    compared = 0
    if args.npy:
        try:
            rows = read_npy(args.npy)
        except (OSError, ValueError, KeyError, struct.error) as e:
            print(f"mcap_readback: {args.npy}: {e}", file=sys.stderr)
            return 2
        fs = float(settings["sample_rate_hz"]) if settings else 20000.0
        if len(rows) != len(telemetry):
            problems.append(f"the NPY holds {len(rows)} samples, the MCAP {len(telemetry)}")
        for row, t in zip(rows, telemetry):
            want = (t["seq"], t["seq"] / fs, t["measurement_um"], t["command_a"],
                    t["reference_um"], t["mode"], t["recording_flags"])
            if tuple(float(v) for v in want) != tuple(row):
                problems.append(f"seq {t['seq']}: NPY row {tuple(row)} != MCAP {want}")
                break
            compared += 1
    result = {
        "file": args.mcap,
        "messages": counts,
        "samples": len(telemetry),
        "first_seq": telemetry[0]["seq"] if telemetry else None,
        "last_seq": telemetry[-1]["seq"] if telemetry else None,
        "events": len(events),
        "event_kinds": sorted({e.get("kind") for e in events}),
        "timing_snapshots": len(timing),
        "timing_histograms": len(histograms),
        "histogram_names": sorted({h["name"] for h in histograms}),
        "histograms_decoded": sum(h["decoded_count"] is not None for h in histograms),
        "histogram_intervals": histograms,
        "attachments": attachments,
        "settings_toml_bytes": len(settings.get("settings_toml", "")) if settings else 0,
        "npy_rows_compared": compared,
        "problems": problems,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
