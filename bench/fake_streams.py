"""Publish synthetic joints (333 Hz), forces (1 kHz) and pose (120 Hz) for the pipeline benchmark.

python bench/fake_streams.py --connect tcp/127.0.0.1:PORT --rig bench --duration 10
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.messages import ENCODING, Forces, Joints, Pose
from common.session import ZenohOptions, open_session

Q = list(np.deg2rad([-5, 26, 58, 51, 5, 27, 59, 51, 0, 0, 10, 10, 77, 10, 68, 11]))  # the tripod posture
#: sensor-frame forces (N) that make this posture a force-closure tripod at mu = 0.4 (index and
#: middle read at 63 and 67 degrees off the dome's axis, inside its valid region; Q_LRW 0.0031 N
#: for unit primitives, 0.0089 N for the measured ones), so that every set runs the whole core:
#: a grasp that is not force closure ends the hull's search early
FORCES = {
    "index": [1.51, 0.66, 0.85],
    "middle": [1.71, -0.94, 0.82],
    "ring": [0.0, 0.0, 0.0],
    "thumb": [-0.47, -0.33, 2.8],
}
#: the ring finger's force for ``--fingers 4`` (66 degrees off its dome's axis), still force closure
RING = [1.6, -1.2, 0.9]
OBJECT = [0.36, -0.05, 0.24]  # the object receiver in the tracker frame (m), axes as the tracker's
#: sensor noise, so that no sample repeats the last (the service caches kinematics and the object
#: transform while their inputs hold): potentiometer joints (rad), Fastrak position (m) and angle (rad)
JOINT_NOISE = 5e-4
POSITION_NOISE = 5e-5
ANGLE_NOISE = 1e-4


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--rig", default="bench")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--fingers", type=int, choices=(3, 4), default=3, help="3: the tripod; 4: the ring finger too")
    args = p.parse_args()
    forces = FORCES if args.fingers == 3 else {**FORCES, "ring": RING}
    enc = zenoh.Encoding(ENCODING)
    block = zenoh.CongestionControl.BLOCK
    with open_session(ZenohOptions(connect=[args.connect])) as session:
        pubs = {
            k: session.declare_publisher(f"graspq/{args.rig}/{k}", encoding=enc, congestion_control=block)
            for k in ("hand/joints", "tactile/forces", "tracker/pose")
        }
        time.sleep(0.5)
        start = time.monotonic()
        wall_start = time.time()
        rng = np.random.default_rng(0)
        tick = 0
        while time.monotonic() - start < args.duration:
            due = start + tick * 0.001
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.time()
            if tick % 3 == 0:
                joints = list(np.asarray(Q) + rng.normal(0, JOINT_NOISE, 16))
                pubs["hand/joints"].put(Joints(now, tick, joints).encode())
            if tick % 8 == 0:
                position = list(np.asarray(OBJECT) + rng.normal(0, POSITION_NOISE, 3))
                turn = np.append(1.0, rng.normal(0, ANGLE_NOISE / 2, 3))  # a small rotation, as a quaternion
                orientation = list(turn / np.linalg.norm(turn))
                pubs["tracker/pose"].put(Pose(now, tick, position, orientation).encode())
            noisy = {f: list(np.asarray(v) + rng.normal(0, 0.02, 3)) for f, v in forces.items()}
            # stamped with the capture time, as the tactile driver does (a late read is back-dated
            # by the sample period), so samples sent late after a stall stay 1 ms apart
            captured = min(wall_start + tick * 0.001, time.time())
            pubs["tactile/forces"].put(Forces(captured, tick, noisy).encode())
            tick += 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
