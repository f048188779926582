"""`python -m fdn.nn.build [-v]`: compile fdn's C++ CPU kernels (fdn/nn/_ext.py).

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
        print(f"[fdn] WARNING: fdn's C++ CPU kernels (deformable convolution, pixel rays) were not built ({exc}); "
              f"fdn uses its pure-torch paths (several times slower on CPU)", file=sys.stderr)
        return 0
    print(f"[fdn] C++ CPU kernels: {path.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
