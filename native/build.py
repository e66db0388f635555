"""Compile the native kernel-application op against the installed TensorFlow.

Usage: python native/build.py  -> native/_weighted_average_op.so (skipped when up to date).
The op is optional: weighted_average.py falls back to its XLA implementation without it, so a
build that fails (another compiler, another CPU) prints one line and exits 0.
"""

import os
import subprocess
import sys

import tensorflow as tf

# -mno-avx512fp16: the Eigen headers shipped with TensorFlow do not compile with GCC 12 when
# AVX512-FP16 is enabled (as -march=native does on this CPU).
HERE = os.path.dirname(os.path.abspath(__file__))
SOURCE = os.path.join(HERE, "weighted_average_op.cc")
LIBRARY = os.path.join(HERE, "_weighted_average_op.so")


def main():
    if os.path.exists(LIBRARY) and os.path.getmtime(LIBRARY) >= max(os.path.getmtime(SOURCE), os.path.getmtime(tf.__file__)):
        return
    tmp = LIBRARY + f".{os.getpid()}.tmp"
    command = (["g++", "-O3", "-march=native", "-mno-avx512fp16", "-Wno-deprecated-declarations", "-fPIC", "-shared", SOURCE, "-o", tmp]
               + tf.sysconfig.get_compile_flags() + tf.sysconfig.get_link_flags())
    print("building", os.path.relpath(LIBRARY), file=sys.stderr)
    try:
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            errors = [line for line in result.stderr.splitlines() if "error" in line] or result.stderr.splitlines()[-1:]
            print(f"native/build.py: the native op did not build ({(errors or ['no output'])[0].strip()}); "
                  "kernel application uses the XLA implementation", file=sys.stderr)
            return
        os.replace(tmp, LIBRARY)
    except OSError as e:   # no compiler
        print(f"native/build.py: the native op did not build ({e}); kernel application uses the XLA "
              "implementation", file=sys.stderr)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


if __name__ == "__main__":
    main()
