"""A robot-side loop: run a sub-task, stream its frames to `spom serve`, retry when it failed.

The "robot" replays episodes of a dataset with frames (an SP-MW build): its first attempts are
failed episodes of the instruction's task, then a successful one, so the loop shows a retry.

    spom serve --checkpoint runs/demo/checkpoint &
    python examples/retry_loop.py --data runs/demo/data --task drawer-open
"""

import argparse
import os

from spom.client import Client
from spom.data.layout import read_dataset


class ReplayRobot:
    """attempt() → (before image, frames) of the next recorded episode: failures first."""

    def __init__(self, data, task):
        eps = [e for e in read_dataset(data).all_episodes() if e.task == task and e.frames]
        if not eps:
            raise SystemExit(f"{data}: no episode of task {task!r} with frames/")
        self.queue = sorted(eps, key=lambda e: e.label)  # False (failed) before True
        self.instruction = next(e for e in eps if e.label).instruction

    def attempt(self):
        e = self.queue.pop(0)
        return e.before, e.frames


def main():
    a = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    a.add_argument("--url", default="http://127.0.0.1:8000")
    a.add_argument("--data", required=True)
    a.add_argument("--task", default="drawer-open")
    a.add_argument("--tries", type=int, default=3)
    args = a.parse_args()
    robot, client = ReplayRobot(args.data, args.task), Client(args.url, api_key=os.environ.get("SPOM_API_KEY"))
    for attempt in range(1, args.tries + 1):
        before, frames = robot.attempt()
        with client.stream(robot.instruction, before) as stream:
            for i, frame in enumerate(frames):  # a real robot pushes camera frames as it moves
                stream.push(frame)
                if stream.alarm:  # success confirmed: stop early, move on
                    break
        print(f"attempt {attempt}: '{robot.instruction}' -> {'success' if stream.alarm else 'failure'} "
              f"(P = {stream.probs[-1]:.2f} at frame {i})")
        if stream.alarm:
            return 0
    print(f"gave up after {args.tries} attempts")
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
