"""A stand-in child for supervisor tests: sleep, then exit with a code (`--sleep S --code C`)."""

import argparse
import time

p = argparse.ArgumentParser()
p.add_argument("--sleep", type=float, default=0.0)
p.add_argument("--code", type=int, default=0)
a = p.parse_args()
time.sleep(a.sleep)
raise SystemExit(a.code)
