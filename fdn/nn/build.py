"""`python -m fdn.nn.build [-v]`: compile the C++ deformable-convolution kernel (fdn/nn/_ext.py).

Exits 0 with a one-line warning when it cannot be built: fdn then uses the
pure-torch path, which is correct but several times slower on CPU.
"""

from __future__ import annotations

import sys

from fdn.nn import _ext


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    try:
        path = _ext.build(verbose="-v" in args)
    except Exception as exc:  # a missing compiler or headers: warn, keep the fallback
        print(f"[fdn] WARNING: the C++ deformable-convolution kernel was not built ({exc}); "
              f"fdn uses the pure-torch path (several times slower on CPU)", file=sys.stderr)
        return 0
    print(f"[fdn] C++ deformable-convolution kernel: {path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
