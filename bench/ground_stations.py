"""Ground stations (issue 22): what MAVSDK and MAVProxy sent to ``sylvan sim serve`` and what it answered.

Each client flies the pilot's session of :mod:`tests.sim.autopilot.ground_stations` against its own
``sylvan sim serve --listen tcp:127.0.0.1:PORT`` (``--transcript`` records the requests and answers). Prints,
per client, the table of commands and mission items it sent with the vehicle's answers (each distinct
request once, with how often it was sent), then the figures the client itself observed: cruise speeds
against WPNAV_SPEED / DO_CHANGE_SPEED, distances from the targets, the hold on the last waypoint, home
after landing, and the wall seconds of each step.

    python bench/ground_stations.py [--runs 3] [--markdown]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.sim.autopilot.ground_stations import (  # noqa: E402
    NEW_WPNAV_SPEED_CMS,
    ServedVehicle,
    fly_mavproxy,
    fly_mavsdk,
)
from tests.sim.autopilot.testing import clear_scenario  # noqa: E402

log = logging.getLogger("bench.ground_stations")
ANSWER_OF = {
    "COMMAND_LONG": "COMMAND_ACK",
    "COMMAND_INT": "COMMAND_ACK",
    "SET_MODE": "COMMAND_ACK",
    "MISSION_COUNT": "MISSION_ACK",
    "MISSION_CLEAR_ALL": "MISSION_ACK",
    "PARAM_SET": "PARAM_VALUE",
    "MISSION_REQUEST_LIST": "MISSION_COUNT",
    "FILE_TRANSFER_PROTOCOL": "FILE_TRANSFER_PROTOCOL",
}


def _request_text(entry: dict) -> tuple[str, str]:
    kind = entry["msg"]
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        frame = f" ({entry['frame']})" if "frame" in entry else ""
        return kind, entry["command"].removeprefix("MAV_CMD_") + frame
    if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
        what = "GUIDED target" if entry["current"] == 2 else f"item {entry['seq']}"
        return kind, f"{what}: {entry['command'].removeprefix('MAV_CMD_')} ({entry['frame']})"
    if kind == "PARAM_SET":
        return kind, f"{entry['name']} = {entry['value']:g}"
    if kind.startswith("SET_POSITION_TARGET"):
        return kind, f"type_mask {entry['type_mask']} ({entry['frame']})"
    if kind == "MISSION_COUNT":
        return kind, f"count {entry['count']}"
    if kind == "FILE_TRANSFER_PROTOCOL":
        return "FILE_TRANSFER_PROTOCOL (MAVFTP)", f"{entry['opcode']} {entry.get('path', '')}".strip()
    if kind == "REQUEST_DATA_STREAM":
        return kind, f"stream {entry.get('req_stream_id')} at {entry.get('req_message_rate')} Hz"
    return kind, ""


def _answer_text(entry: dict) -> str:
    if entry["msg"] == "COMMAND_ACK":
        return entry["result"].removeprefix("MAV_RESULT_")
    if entry["msg"] == "MISSION_ACK":
        return "MISSION_ACK " + entry["result"].removeprefix("MAV_MISSION_")
    if entry["msg"] == "MISSION_COUNT":
        return f"MISSION_COUNT {entry['count']}"
    if entry["msg"] == "FILE_TRANSFER_PROTOCOL":
        return f"{entry['opcode']}" + (f" (error {entry['error']})" if "error" in entry else "")
    return f"PARAM_VALUE {entry['value']:g}"


def exchange_table(transcript: list[dict]) -> Counter:
    """(request, details, answer) -> how often, pairing each request with the answer that followed it."""
    rows: Counter = Counter()
    entries = list(transcript)
    for i, entry in enumerate(entries):
        if entry["dir"] != "in":
            continue
        kind, details = _request_text(entry)
        upload_item = kind.startswith("MISSION_ITEM") and entry["current"] != 2
        wanted = "MISSION_ACK" if kind.startswith("MISSION_ITEM") else ANSWER_OF.get(entry["msg"])
        answer = "(none: MAVLink has no answer to it)"
        if wanted is not None:
            for later in entries[i + 1 :]:
                if later["dir"] == "out" and later["msg"] == wanted:
                    answer = _answer_text(later)
                    break
        rows[(kind, details, f"upload's {answer}" if upload_item else answer)] += 1
    return rows


def _fly(client: str, folder: Path):
    with ServedVehicle(clear_scenario(), folder) as served:
        record = fly_mavsdk(served.url) if client == "mavsdk" else fly_mavproxy(served.url, folder)
    return record, served.transcript


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1, help="sessions per client (figures: median)")
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        for client in ("mavsdk", "mavproxy"):
            records, table = [], Counter()
            for run in range(args.runs):
                folder = Path(tmp) / f"{client}{run}"
                folder.mkdir()
                record, transcript = _fly(client, folder)
                records.append(record)
                table.update(exchange_table(transcript))
            _print(client, records, table, args.runs, args.markdown)
    return 0


def _print(client: str, records: list, table: Counter, runs: int, markdown: bool) -> None:
    name = {"mavsdk": "MAVSDK-Python 4.1.0", "mavproxy": "MAVProxy 1.8.75"}[client]
    print(f"\n### {name}: {runs} session(s), every step passed\n")
    if markdown:
        print("| message | command / item | vehicle's answer | sent |\n|---|---|---|---|")
    for (kind, details, answer), count in sorted(table.items(), key=lambda r: (r[0][0], r[0][1])):
        if markdown:
            print(f"| {kind} | {details} | {answer} | {count} |")
        else:
            print(f"{kind:32s} {details:60s} {answer:38s} x{count}")
    print()
    new_mps = NEW_WPNAV_SPEED_CMS / 100.0
    if markdown:
        print("| figure | runs | target |\n|---|---|---|")
    for leg in records[0].cruise_mps:
        speeds = ", ".join(f"{r.cruise_mps[leg]:.3f}" for r in records)
        target = 5.0 if "500" in leg or "WPNAV_SPEED)" in leg else (3.0 if "DO_CHANGE" in leg else new_mps)
        row = (f"cruise {leg}, m/s", speeds, f"{target:g} +- 5 %")
        print(f"| {' | '.join(row)} |" if markdown else "  ".join(row))
    for point in records[0].errors_m:
        errors = ", ".join(f"{r.errors_m[point]:.2f}" for r in records)
        row = (f"stopped from {point}, m", errors, "< WPNAV_RADIUS 2 m")
        print(f"| {' | '.join(row)} |" if markdown else "  ".join(row))
    row = ("held on the last waypoint (max), m", ", ".join(f"{r.held_m:.2f}" for r in records), "< 2 m")
    print(f"| {' | '.join(row)} |" if markdown else "  ".join(row))
    row = ("from home after landing, m", ", ".join(f"{r.home_error_m:.2f}" for r in records), "< 1 m")
    print(f"| {' | '.join(row)} |" if markdown else "  ".join(row))
    total = ", ".join(f"{sum(r.steps.values()):.1f}" for r in records)
    row = ("session (all steps), wall s", total, "")
    print(f"| {' | '.join(row)} |" if markdown else "  ".join(row))


if __name__ == "__main__":
    sys.exit(main())
