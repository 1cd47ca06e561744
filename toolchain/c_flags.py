"""The compiler flags of a firmware build of the generated C: the one its numbers depend on, the strict
warnings it compiles clean under, and the Cortex-M4F target (`iol-gen firmware`'s integration note, the
design report's code size)."""
from __future__ import annotations

REQUIRED_FLAGS = ["-ffp-contract=off"]   # the generated numbers depend on it (see NAME.h)
STRICT_FLAGS = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wconversion",
                "-Wdouble-promotion", "-O2", *REQUIRED_FLAGS]
CORTEX_M4F_FLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]
