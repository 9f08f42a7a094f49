"""Makes torch-sys's generated C wrappers compile against an older libtorch.

    python3 stub_ops.py FILE LINE [LINE ...]

FILE is a copy of torch-sys's `libtch/torch_api_generated.cpp`; each LINE is a line the
C++ compiler rejected against the older headers (an operator the older libtorch does not
have, or has with other arguments). The body of every wrapper holding such a line is
replaced by a throw, which tch's PROTECT turns into an ordinary tch error ("not in this
libtorch") should anything call it; every other wrapper is left as it is. delayrl calls
none of the stubbed operators (the GPU check's CPU run is the proof). Prints the names
of the wrappers it stubbed.
"""

import re
import sys


def main() -> int:
    path = sys.argv[1]
    # From the bottom up, so the lines above keep their numbers.
    bad = sorted({int(n) for n in sys.argv[2:]}, reverse=True)
    lines = open(path, encoding="utf-8").read().split("\n")
    head = re.compile(r"^\S.*\b(atg_\w+)\(.*\{\s*$")
    stubbed = []
    done = set()
    for n in bad:
        i = n - 1
        # The wrapper's first line: the nearest line above that opens a function.
        start = i
        while start >= 0 and not head.match(lines[start]):
            start -= 1
        if start < 0:
            print(f"stub_ops: line {n} is in no wrapper", file=sys.stderr)
            return 1
        if start in done:
            continue
        end = start + 1
        while end < len(lines) and lines[end] != "}":
            end += 1
        if end == len(lines):
            print(f"stub_ops: the wrapper at line {start + 1} does not end", file=sys.stderr)
            return 1
        name = head.match(lines[start]).group(1)
        lines[start + 1 : end] = [
            "  PROTECT(",
            f'    throw std::runtime_error("{name[4:]} is not in this libtorch");',
            "  )",
        ]
        done.add(start)
        stubbed.append(name)
    open(path, "w", encoding="utf-8").write("\n".join(lines))
    print(" ".join(stubbed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
