"""``python -m moenerf.fields.native``: build the native library (lookups, sampling, sums; if needed) and say which path runs."""

from __future__ import annotations

import sys

from moenerf.fields import native


def main() -> int:
    lib = native.load()
    if lib is None:
        print(f"moenerf native kernels: not in use ({native.reason()}); the PyTorch path runs")
        return 0
    print(f"moenerf native kernels: in use ({lib._name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
