"""Compile the native kernel-application op against the installed TensorFlow.

Usage: python native/build.py  -> native/_weighted_average_op.so (skipped when up to date).
The op is optional: weighted_average.py falls back to its XLA implementation without it.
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
        subprocess.run(command, check=True)
        os.replace(tmp, LIBRARY)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


if __name__ == "__main__":
    main()
