"""Post a recorded observation file to /act.

    python -m clients --url http://127.0.0.1:8000 --instruction "..." observation.msgpack [more files]

Each file holds one observation (msgpack with ndarray ext, or JSON with base64 arrays), in
the order given; the steps are 0, n_action_steps, ... Prints one line per response.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cbfocus import wire
from clients.client import FocusClient, FocusClientError


def load_observation(path: str) -> dict:
    raw = Path(path).read_bytes()
    return wire.loads_json(raw) if path.endswith(".json") else wire.unpackb(raw)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None)
    ap.add_argument("--instruction", help="start a new episode with this instruction")
    ap.add_argument("--episode", help="an existing episode id")
    ap.add_argument("--stride", type=int, default=8, help="env steps between files")
    args = ap.parse_args(argv)
    if not (args.instruction or args.episode):
        ap.error("give --instruction or --episode")
    with FocusClient(args.url, args.token) as c:
        try:
            eid = args.episode or c.new_episode(args.instruction)["episode_id"]
            for i, f in enumerate(args.files):
                r = c.act(eid, i * args.stride, load_observation(f))
                print(f"{f}: episode {eid} step {r.step} sub-goal {r.sub_goal_index} ({r.sub_goal}) "
                      f"actions {tuple(r.actions.shape)} done={r.episode_done} total_ms={r.timing_ms.get('total')}")
                if r.episode_done:
                    break
        except FocusClientError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
