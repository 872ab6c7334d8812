"""An independent LSL inlet (pylsl from PyPI, the LSL project's own binding) that records, like
LabRecorder, every stream whose source id it is given: it resolves each, opens one inlet per
source id with recovery on (so a stream that ends and comes back under the same source id, after
a server restart, flows on into the same inlet; it prints `subscribed <source id>` once one is
open), and pulls until the stop file appears. It then
writes what it got as JSON: per source id the stream's header and every sample with its
timestamp. Run it with LSLAPICFG naming lsl/lsl_api.cfg so its discovery stays on this machine.

    python3 inlet.py OUT.json STOP_FILE SOURCE_ID...
"""

import json
import sys
import time
from pathlib import Path

import pylsl


def main(out: str, stop_file: str, source_ids: list[str]) -> None:
    inlets: dict[str, pylsl.StreamInlet] = {}
    got = {sid: {"resolved_at": None, "headers": [], "timestamps": [], "samples": []} for sid in source_ids}
    stop = Path(stop_file)
    stop_seen = None
    while stop_seen is None or time.monotonic() - stop_seen < 1.5:
        if stop_seen is None and stop.exists():
            stop_seen = time.monotonic()
        for sid in source_ids:
            if sid not in inlets:
                found = pylsl.resolve_byprop("source_id", sid, minimum=1, timeout=1.0)
                if found:
                    inlet = pylsl.StreamInlet(found[0], max_buflen=120, recover=True)
                    inlet.open_stream(timeout=5)
                    inlets[sid] = inlet
                    got[sid]["resolved_at"] = pylsl.local_clock()
                    got[sid]["headers"].append(inlet.info(timeout=5).as_xml())
                    print(f"subscribed {sid}", flush=True)
                continue
            samples, timestamps = inlets[sid].pull_chunk(timeout=0.0, max_samples=4096)
            got[sid]["samples"].extend(samples)
            got[sid]["timestamps"].extend(timestamps)
        time.sleep(0.02)
    for sid, inlet in inlets.items():
        # After a recovery the inlet describes the outlet it reconnected to.
        got[sid]["headers"].append(inlet.info(timeout=5).as_xml())
    Path(out).write_text(json.dumps(got, allow_nan=True))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
