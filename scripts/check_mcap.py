#!/usr/bin/env python3
"""Independent reader of an msmd MCAP log (docs/mcap.md).

Uses the Python `mcap` package with `mcap-ros1-support`
(pip install mcap mcap-ros1-support), not msmd's own code, and prints one JSON object:
sample count, seq gaps, the first and last samples' fields, the metadata keys, the
event count, the `/msm/model` messages (the hysteresis model in force from a cycle on,
decoded and checked against the topic's JSON schema's required keys) and whether the file
has its summary.

Usage: python3 scripts/check_mcap.py FILE.mcap
Exit status 2 on a file that cannot be read.
"""

import json
import sys

from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory

FIELDS = [
    "seq", "t", "mode", "reference", "position", "position_filtered", "error",
    "u_ff", "u_pi", "current", "flags", "wake_latency_us", "cycle_time_us",
    "position_true",
]


def main(argv):
    if len(argv) != 2:
        print("usage: check_mcap.py FILE.mcap", file=sys.stderr)
        return 2
    path = argv[1]
    out = {
        "file": path,
        "samples": 0,
        "seq_gaps": 0,
        "missing_samples": 0,
        "first": None,
        "last": None,
        "metadata": {},
        "events": 0,
        "event_kinds": {},
        "models": [],
        "has_summary": False,
    }
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            out["has_summary"] = summary is not None
            if summary is not None and summary.statistics is not None:
                out["summary_message_count"] = summary.statistics.message_count
            for m in reader.iter_metadata():
                out["metadata"][m.name] = sorted(m.metadata.keys())
                if m.name == "msmd":
                    out["rate_hz"] = float(m.metadata.get("rate_hz", "nan"))
            prev = None
            for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/msm/sample"], log_time_order=False
            ):
                if schema.name != "msmd/Sample" or schema.encoding != "ros1msg":
                    raise ValueError("unexpected schema %r/%r" % (schema.name, schema.encoding))
                # A log older than a field has none (docs/mcap.md, "Old and new logs").
                row = {k: getattr(decoded, k, None) for k in FIELDS}
                row["log_time"] = message.log_time
                if message.publish_time != message.log_time:
                    raise ValueError("publish_time != log_time at seq %d" % row["seq"])
                if prev is not None and row["seq"] != prev + 1:
                    out["seq_gaps"] += 1
                    out["missing_samples"] += max(0, row["seq"] - prev - 1)
                prev = row["seq"]
                if out["first"] is None:
                    out["first"] = row
                out["last"] = row
                out["samples"] += 1
            for schema, channel, message in reader.iter_messages(
                topics=["/msm/event"], log_time_order=False
            ):
                ev = json.loads(message.data)
                out["events"] += 1
                kind = ev.get("event", "?")
                out["event_kinds"][kind] = out["event_kinds"].get(kind, 0) + 1
            for schema, channel, message in reader.iter_messages(
                topics=["/msm/model"], log_time_order=False
            ):
                if schema.name != "msmd.Model" or schema.encoding != "jsonschema":
                    raise ValueError("unexpected schema %r/%r" % (schema.name, schema.encoding))
                if channel.message_encoding != "json":
                    raise ValueError("/msm/model is not JSON: %r" % channel.message_encoding)
                spec = json.loads(schema.data)
                m = json.loads(message.data)
                for key in spec["required"]:
                    if key not in m:
                        raise ValueError("/msm/model message without %r" % key)
                model = m["model"]
                for key in spec["properties"]["model"]["required"]:
                    if key not in model:
                        raise ValueError("/msm/model model without %r" % key)
                n = len(model["alpha"])
                if any(len(model[k]) != n for k in ("beta", "gamma", "m")):
                    raise ValueError("/msm/model: operator lists of unequal length")
                if m["source"] not in spec["properties"]["source"]["enum"]:
                    raise ValueError("/msm/model: unknown source %r" % m["source"])
                m["operators"] = n
                m["log_time"] = message.log_time
                out["models"].append(m)
    except Exception as e:  # noqa: BLE001 - report any failure as a clear message
        print("check_mcap.py: %s: %s: %s" % (path, type(e).__name__, e), file=sys.stderr)
        return 2
    print(json.dumps(out, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
