"""``python -m failrag_verdicts watch --camera NAME``: print each verdict as it arrives."""

import argparse
import json
import sys

from .client import VerdictSubscriber
from .contract import IncompatibleAgent


def main() -> int:
    parser = argparse.ArgumentParser(prog="failrag_verdicts", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    w = sub.add_parser("watch", help="print a camera's verdicts as they arrive")
    w.add_argument("--camera", required=True, help="camera id, as the bridge publishes it")
    w.add_argument("--ipc-prefix", help="iceoryx2 prefix of the deployment (the agent config's ipc_prefix)")
    w.add_argument("--count", type=int, help="exit after this many verdicts")
    w.add_argument("--timeout", type=float, help="exit after this many seconds (status 1 if --count was not reached)")
    w.add_argument("--json", action="store_true", help="print each verdict's JSON body as one line")
    args = parser.parse_args()
    try:
        subscriber = VerdictSubscriber(args.camera, args.ipc_prefix)
    except IncompatibleAgent as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"watching verdicts of {args.camera}", file=sys.stderr, flush=True)
    printed = 0
    try:
        for v in subscriber.verdicts(args.timeout):
            if args.json:
                print(json.dumps(v.body, separators=(",", ":")), flush=True)
            else:
                objects = ", ".join(f"{k}={o.status}" for k, o in v.objects.items())
                vlm = f" vlm={v.vlm_state}" if v.vlm_state else ""
                print(f"window {v.window_id} rev {v.revision}{' final' if v.final else ''} {v.mode} "
                      f"{v.overall_status} nearest={v.nearest_scenario} ({v.nearest_distance:.4f}){vlm}: {objects}",
                      flush=True)
            printed += 1
            if args.count is not None and printed >= args.count:
                return 0
    except KeyboardInterrupt:
        return 0
    except IncompatibleAgent as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        subscriber.close()
    return 1 if args.count is not None else 0


if __name__ == "__main__":
    sys.exit(main())
