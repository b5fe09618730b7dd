"""Peers for the channel tests, run as separate processes: ``python -m tests.rig.stream._peer ROLE ...``.

Roles:
  consume ENDPOINT N DELAY_S   a worker end: take N scans, DELAY_S each, ack them; print "seq set_index" per scan
  hold ENDPOINT N              take N scans and never ack them (then wait to be killed)
  publish ENDPOINT N           publish N previews as fast as possible, then one more after a pause
  last ENDPOINT N              publish probes (set_index -1) until a line comes on stdin, then N previews
                               (2048x2048), and exit at once (as the decoder process ends a session)
"""

import os
import sys
import time

import numpy as np
import zmq

from rig.stream import PreviewPublisher, ScanClient


def main(argv):
    role, endpoint = argv[0], argv[1]
    context = zmq.Context()
    if role in ("consume", "hold"):
        n = int(argv[2])
        delay = float(argv[3]) if role == "consume" else 0.0
        with ScanClient(context, endpoint, window=2) as client:
            got = 0
            while got < n:
                msg = client.recv(10.0)
                if msg is None:
                    print("timeout", flush=True)
                    return 1
                if msg.kind != "scan":
                    continue
                got += 1
                print(msg.seq, msg.meta["set_index"], flush=True)
                if role == "consume":
                    time.sleep(delay)
                    client.ack(msg.seq)
            if role == "hold":
                time.sleep(60)
    elif role == "publish":
        n = int(argv[2])
        with PreviewPublisher(context, endpoint, hwm=2) as pub:
            time.sleep(0.5)  # let the subscription reach the publisher
            image = np.zeros((480, 640), np.uint8)
            for k in range(n):
                pub.publish({"set_index": k}, {"texture": image})
            print("sent", flush=True)
            time.sleep(1.0)
            pub.publish({"set_index": n}, {"texture": image})
            time.sleep(5.0)
    elif role == "last":
        n = int(argv[2])
        pub = PreviewPublisher(context, endpoint)
        probe = np.zeros((1, 1), np.uint8)
        os.set_blocking(sys.stdin.fileno(), False)
        while not sys.stdin.buffer.read1(64):  # the subscription reached us once the test saw a probe
            pub.publish({"set_index": -1}, {"texture": probe})
            time.sleep(0.05)
        image = np.zeros((2048, 2048), np.uint8)  # large: still on its way when the process ends
        for k in range(n):
            pub.publish({"set_index": k}, {"texture": image})
        pub.close()
    context.term()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
