"""Whether the compiled pair law runs as packed (SIMD) code: a check of the built library.

The pair law is written branch-free so that the compiler vectorises it, and a small change of
the source can silently stop that (session 19's lambda did, and the step ran 2.5-2.9 times
slower; docs/PERFORMANCE.md). The law takes one square root per pair for the distance and
more for the dashpots, so its vectorised form holds packed square roots (``sqrtps``/``vsqrtps``
in float, ``sqrtpd``/``vsqrtpd`` in double) and its scalar form holds none. This reads the
disassembly of each instantiation of ``PairRows`` and ``Law`` with ``objdump``.

Example::

    from snowjax.native.vector_check import pair_law_vectorized
    pair_law_vectorized()  # {'float exact': True, ..., 'double smooth': False} on x86-64
"""

from __future__ import annotations

import platform
import re
import shutil
import subprocess

from . import available, build_error, library_path

__all__ = ["pair_law_vectorized"]

_PACKED_SQRT = {"float": re.compile(r"\bv?sqrtps\b"), "double": re.compile(r"\bv?sqrtpd\b")}
# a function's header in `objdump -d -C`: "<address> <float (anonymous namespace)::PairRows<
# float, true, false>(...)>:"; the template arguments are <T, SMOOTH, BOND_DASHPOT>, and
# Law's (inlined into PairRows by GCC 12) add COMPACT
_HEADER = re.compile(r"^[0-9a-f]+ <(?:float|double) .*(?:PairRows|Law)<(float|double), "
                     r"(true|false), (true|false)(?:, (?:true|false))?>\(.*>:$")


def pair_law_vectorized() -> dict[str, bool] | None:
    """For each instantiation of the pair law, whether its machine code has packed square roots.

    Keys are ``"<float|double> <exact|smooth>[ bond dashpot]"``. None where the check cannot be
    made (not x86-64, or no ``objdump``); RuntimeError where the native kernel did not build.

    Example::

        checks = pair_law_vectorized()
        checks is None or checks["float smooth"]  # True where the build vectorised
    """
    if platform.machine() not in ("x86_64", "AMD64") or shutil.which("objdump") is None:
        return None
    if not available():
        raise RuntimeError(f"the native kernel is not available: {build_error()}")
    text = subprocess.run(["objdump", "-d", "-C", "--no-show-raw-insn", str(library_path())],
                          capture_output=True, text=True, check=True).stdout
    found: dict[str, bool] = {}
    key = dtype = None
    for line in text.splitlines():
        head = _HEADER.match(line)
        if head:
            dtype, smooth, dashpot = head.groups()
            key = f"{dtype} {'smooth' if smooth == 'true' else 'exact'}" + (
                " bond dashpot" if dashpot == "true" else "")
            found.setdefault(key, False)
        elif line.endswith(">:"):  # another function begins
            key = None
        elif key is not None and _PACKED_SQRT[dtype].search(line):
            found[key] = True
    return found
