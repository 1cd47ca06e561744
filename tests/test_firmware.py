"""Firmware checks: the float code of every plant cross-compiled for a Cortex-M4F with warnings
as errors and no symbol from outside; the same code on ARM (qemu-arm) equal to the x86-64 build
bit for bit, in float and double; and `make firmware`'s folders, which must compile as they are."""
from __future__ import annotations

import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from toolchain.c_flags import CORTEX_M4F_FLAGS, STRICT_FLAGS
from toolchain.firmware import firmware_files, firmware_generation, firmware_plants

ROOT = Path(__file__).resolve().parent.parent
PLANT_FILES = firmware_plants(ROOT / "plants")
GCC = shutil.which("gcc")
ARM_EABI = {tool: shutil.which(f"arm-none-eabi-{tool}") for tool in ("gcc", "nm", "objdump", "size")}
ARM_LINUX_GCC = shutil.which("arm-linux-gnueabihf-gcc")
QEMU_ARM = shutil.which("qemu-arm")

needs_arm_eabi = pytest.mark.skipif(
    None in ARM_EABI.values() or GCC is None,
    reason="arm-none-eabi-gcc and its binutils not installed (Debian: gcc-arm-none-eabi, "
           "libnewlib-arm-none-eabi; .ci/run installs them)")
needs_qemu = pytest.mark.skipif(
    ARM_LINUX_GCC is None or QEMU_ARM is None or GCC is None or platform.machine() != "x86_64",
    reason="needs an x86-64 host with gcc, arm-linux-gnueabihf-gcc and qemu-arm (Debian: "
           "gcc-arm-linux-gnueabihf, libc6-dev-armhf-cross, qemu-user; .ci/run installs them)")
plants = pytest.mark.parametrize("plant_file", PLANT_FILES, ids=[p.stem for p in PLANT_FILES])

# Host flags on top of STRICT_FLAGS: what test_codegen asks of the generated code too.
HOST_EXTRA_FLAGS = ["-Wshadow", "-Wstrict-prototypes", "-Wmissing-prototypes", "-Wcast-qual"]
SAMPLES = 4000
FIRST_HUGE_Y = 61 * 3 + 7        # the driver's first huge finite y: k % 61 == 7 with specials[(k / 61) % 7] = specials[3]


def _run(command: list[str], **kwargs) -> subprocess.CompletedProcess:
    result = subprocess.run(command, capture_output=True, text=True, **kwargs)
    assert result.returncode == 0, f"{' '.join(map(str, command))}\n{result.stdout}{result.stderr}"
    return result


def _write(generation, folder: Path) -> Path:
    """The generated NAME.h and NAME.c in `folder`; returns NAME.c."""
    folder.mkdir(parents=True, exist_ok=True)
    name = generation.plant.name
    for file_name in (f"{name}.h", f"{name}.c"):
        (folder / file_name).write_text(generation.files[file_name])
    return folder / f"{name}.c"


def external_needs(obj: Path) -> list[str]:
    """What an ARM object needs beyond single-precision FPU instructions: undefined symbols
    (libc, libm, the __aeabi_* software floating-point helpers) and double-precision
    instructions in its disassembly."""
    undefined = _run([ARM_EABI["nm"], "-u", str(obj)]).stdout.split()
    disassembly = _run([ARM_EABI["objdump"], "-d", str(obj)]).stdout
    doubles = re.findall(r"\bv\w+\.f64(?:\.f32)?\b|\bv\w+\.f32\.f64\b", disassembly)
    return sorted(set(undefined) | set(doubles))


def section_sizes(obj: Path) -> dict[str, int]:
    header, values = _run([ARM_EABI["size"], str(obj)]).stdout.splitlines()[:2]
    return {key: int(value) for key, value in zip(header.split()[:3], values.split()[:3])}


# ----------------------------------------------------------------------------------------
# Cortex-M4F: float code, warnings as errors, nothing needed from outside.

def test_there_are_plants_to_check():
    assert PLANT_FILES, "no plants/*.yaml has a design block"


@needs_arm_eabi
@plants
def test_cortex_m4f_float_build_needs_nothing_from_outside(tmp_path, plant_file):
    generation = firmware_generation(plant_file, precision="float", force=True)
    source = _write(generation, tmp_path)
    obj = tmp_path / "step.o"
    _run([ARM_EABI["gcc"], *CORTEX_M4F_FLAGS, *STRICT_FLAGS, "-c", str(source), "-o", str(obj)])
    assert external_needs(obj) == []
    sizes = section_sizes(obj)
    print(f"{generation.plant.name}: Cortex-M4F float {sizes}")
    assert sizes["text"] > 0
    assert sizes["data"] == 0 and sizes["bss"] == 0, f"globals in the generated code: {sizes}"


@needs_arm_eabi
def test_the_cortex_m4f_check_sees_double_arithmetic(tmp_path):
    """The check above can fail: a float function with one double operation in it."""
    source = tmp_path / "promoted.c"
    source.write_text("float scaled(float x);\nfloat scaled(float x) { return (float)(x * 0.1); }\n")
    soft = tmp_path / "m4f.o"
    _run([ARM_EABI["gcc"], *CORTEX_M4F_FLAGS, "-O2", "-c", str(source), "-o", str(soft)])
    assert any(name.startswith("__aeabi_d") or name.startswith("__aeabi_f2d")
               for name in external_needs(soft)), external_needs(soft)
    # a Cortex-M7 with a double-precision FPU does it in instructions: the disassembly shows them
    hard = tmp_path / "m7.o"
    _run([ARM_EABI["gcc"], "-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard",
          "-O2", "-c", str(source), "-o", str(hard)])
    assert any(".f64" in item for item in external_needs(hard)), external_needs(hard)


# ----------------------------------------------------------------------------------------
# ARM (qemu-arm) against x86-64: the same bits.

def driver_source(name: str, precision: str, num_outputs: int | None = None) -> str:
    """A main.c that runs NAME_step on SAMPLES fixed inputs and prints, per sample, the bit
    patterns of u_k, the newest observer estimate w and the observer state zhat (for a MIMO
    plant, `num_outputs` = m: every entry of the vectors u and w, and all of zhat).

    y: a linear-congruential sequence scaled by powers of 2 (exact in float), with NaN, the
    infinities, a huge value, the largest finite, a subnormal and -0 mixed in; r: steps of
    +-1, with the same special values now and then. Output i of a MIMO plant draws its own y from
    the sequence, its command steps 100 i samples later, and its special values come 20 i
    (y) and 30 i (r) samples after output 0's, so that one output's special value meets ordinary
    values on the others.
    """
    if precision == "float":
        bits_type, print_format = "uint32_t", '"%08lx ", (unsigned long)bits'
        specials = ["0x7fc00000u", "0x7f800000u", "0xff800000u", "0x7e967699u", "0x7f7fffffu",
                    "0x00000001u", "0x80000000u"]
    else:
        bits_type, print_format = "uint64_t", '"%016llx ", (unsigned long long)bits'
        specials = ["0x7ff8000000000000u", "0x7ff0000000000000u", "0xfff0000000000000u",
                    "0x7e37e43c8800759cu", "0x7fefffffffffffffu", "0x0000000000000001u",
                    "0x8000000000000000u"]
    macro = name.upper()
    preamble = f"""\
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include "{name}.h"

typedef {name}_real_t real;
static const {bits_type} specials[] = {{{", ".join(specials)}}};
#define SPECIALS (sizeof specials / sizeof specials[0])

static real from_bits({bits_type} bits) {{ real v; memcpy(&v, &bits, sizeof v); return v; }}
static void print_bits(real v) {{ {bits_type} bits; memcpy(&bits, &v, sizeof bits); printf({print_format}); }}

static real measured(uint32_t *seed, uint32_t k)
{{
    *seed = 1103515245u * *seed + 12345u;
    return (real)((int32_t)(*seed >> 8) - 8388608) / (real)8388608 * (real)(1u << (k % 5u)) / (real)4;
}}

static real command(uint32_t k) {{ return ((k / 400u) % 2u == 0u) ? (real)1 : (real)-1; }}

int main(void)
{{
    {name}_state_t state;
    uint32_t seed = 12345u, k;
    {name}_init(&state);
    for (k = 0u; k < {SAMPLES}u; ++k) {{
        uint32_t i, newest;
"""
    if num_outputs is None:
        body = f"""\
        real y = measured(&seed, k), r = command(k);
        if (k % 61u == 7u) y = from_bits(specials[(k / 61u) % SPECIALS]);
        if (k % 89u == 11u) r = from_bits(specials[(k / 89u) % SPECIALS]);
        print_bits({name}_step(&state, y, r));
        newest = (state.head == 0u) ? {macro}_HISTORY_LENGTH - 1u : state.head - 1u;
        print_bits(state.w_history[newest]);
        for (i = 0u; i < {macro}_RELATIVE_DEGREE; ++i) print_bits(state.zhat[i]);
"""
    else:
        body = f"""\
        real y[{macro}_NUM_OUTPUTS], r[{macro}_NUM_OUTPUTS], u[{macro}_NUM_OUTPUTS];
        for (i = 0u; i < {macro}_NUM_OUTPUTS; ++i) {{
            y[i] = measured(&seed, k);
            r[i] = (k < 100u * i) ? (real)0 : command(k - 100u * i);
            if ((k + 61u - 20u * i % 61u) % 61u == 7u) y[i] = from_bits(specials[(k / 61u) % SPECIALS]);
            if ((k + 89u - 30u * i % 89u) % 89u == 11u) r[i] = from_bits(specials[(k / 89u) % SPECIALS]);
        }}
        {name}_step(&state, y, r, u);
        newest = (state.head == 0u) ? {macro}_HISTORY_LENGTH - 1u : state.head - 1u;
        for (i = 0u; i < {macro}_NUM_OUTPUTS; ++i) print_bits(u[i]);
        for (i = 0u; i < {macro}_NUM_OUTPUTS; ++i) print_bits(state.w_history[newest][i]);
        for (i = 0u; i < {macro}_OBSERVER_STATES; ++i) print_bits(state.zhat[i]);
"""
    return preamble + body + """\
        printf("\\n");
    }
    return 0;
}
"""


@needs_qemu
@plants
@pytest.mark.parametrize("precision", ["float", "double"])
def test_arm_build_under_qemu_equals_x86_64_bit_for_bit(tmp_path, plant_file, precision):
    generation = firmware_generation(plant_file, precision=precision, force=True)
    source = _write(generation, tmp_path)
    driver = tmp_path / "driver.c"
    plant = generation.plant
    driver.write_text(driver_source(plant.name, precision, len(plant.outputs) if plant.is_mimo else None))
    common = ["-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Werror", f"-I{tmp_path}",
              str(source), str(driver)]
    _run([GCC, *common, "-o", str(tmp_path / "x86_64")])
    _run([ARM_LINUX_GCC, "-static", *common, "-o", str(tmp_path / "arm")])
    on_x86 = _run([str(tmp_path / "x86_64")]).stdout.splitlines()
    on_arm = _run([QEMU_ARM, str(tmp_path / "arm")]).stdout.splitlines()
    assert len(on_x86) == SAMPLES
    # not a vacuous identity: the controller moved until the first huge finite y (sample 190,
    # 0x7e967699 or its double twin), and nothing it returned or kept is NaN or infinite (the special
    # inputs were dropped). A slow observer (coupled_tanks: poles -1.24) takes that huge y in and then
    # stays near the top of the range, every later sample dropped because its new values overflow:
    # the same on both machines, so the identity below still holds bit for bit.
    assert len(set(on_x86[:FIRST_HUGE_Y])) > FIRST_HUGE_Y // 2
    exponent = (0xff << 23) if precision == "float" else (0x7ff << 52)
    assert all(int(bits, 16) & exponent != exponent for line in on_x86 for bits in line.split())
    differing = [k for k, (a, b) in enumerate(zip(on_x86, on_arm)) if a != b]
    assert on_arm == on_x86, f"{len(differing)} samples differ, first at k = {differing[:1]}"


@needs_qemu
def test_fused_multiply_add_would_change_the_bits(tmp_path):
    """Why the note asks for -ffp-contract=off: an ARM FPU with fused multiply-add (VFPv4)
    and contraction allowed gives other numbers, which the comparison above would catch."""
    generation = firmware_generation(ROOT / "plants" / "third_order.yaml", precision="double",
                                     force=True)
    source = _write(generation, tmp_path)
    driver = tmp_path / "driver.c"
    driver.write_text(driver_source(generation.plant.name, "double"))
    common = ["-std=c99", "-O2", f"-I{tmp_path}", str(source), str(driver)]
    _run([GCC, *common, "-ffp-contract=off", "-o", str(tmp_path / "x86_64")])
    outputs = {}
    for contract in ("off", "fast"):
        executable = tmp_path / f"arm_{contract}"
        _run([ARM_LINUX_GCC, "-static", "-mfpu=vfpv4", f"-ffp-contract={contract}", *common,
              "-o", str(executable)])
        outputs[contract] = _run([QEMU_ARM, str(executable)]).stdout
    on_x86 = _run([str(tmp_path / "x86_64")]).stdout
    assert outputs["off"] == on_x86
    assert outputs["fast"] != on_x86


# ----------------------------------------------------------------------------------------
# make firmware: the folders, as written, compile for the host and for the Cortex-M4F.

def _package(out_dir: Path, *options: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toolchain.cli", "firmware", str(out_dir), *options],
                          cwd=ROOT, capture_output=True, text=True)


def _folders(out_dir: Path) -> list[Path]:
    """The plant folders (write_folder keeps a hidden lock file beside each)."""
    return sorted(p for p in out_dir.iterdir() if p.is_dir() and not p.name.startswith("."))


def _note_number(note: str, pattern: str) -> str:
    match = re.search(pattern, note)
    assert match, f"{pattern!r} not in the note"
    return match.group(1)


@pytest.fixture(scope="module")
def firmware_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("firmware")
    result = _package(out, "--force")
    assert result.returncode == 0, result.stderr
    return out


def test_make_firmware_writes_one_folder_per_plant(firmware_folder, monkeypatch):
    monkeypatch.chdir(ROOT)             # where make runs it: the headers name plants/NAME.yaml
    assert [p.name for p in _folders(firmware_folder)] == \
        sorted(firmware_generation(path, force=True).plant.name for path in PLANT_FILES)
    for path in PLANT_FILES:
        generation = firmware_generation(path.relative_to(ROOT), force=True)
        name = generation.plant.name
        folder = firmware_folder / name
        assert sorted(p.name for p in folder.iterdir()) == sorted([".iol-gen-manifest", f"{name}.h", f"{name}.c",
                                                                  "main.c"])
        # the controller files are the ones `iol-gen generate` writes
        for file_name in (f"{name}.h", f"{name}.c"):
            assert (folder / file_name).read_text() == generation.files[file_name]
        assert (folder / "main.c").read_text() == firmware_files(generation)["main.c"]


def test_make_firmware_is_deterministic(firmware_folder, tmp_path):
    result = _package(tmp_path, "--force")
    assert result.returncode == 0, result.stderr
    for folder in _folders(firmware_folder):
        for path in folder.iterdir():
            assert (tmp_path / folder.name / path.name).read_bytes() == path.read_bytes()


def test_the_note_says_what_the_plant_file_says(firmware_folder):
    """Call rate, precision and saturation in the note, against the plant file's own numbers."""
    for path in PLANT_FILES:
        plant = firmware_generation(path, force=True).plant
        note = (firmware_folder / plant.name / "main.c").read_text()
        assert float(_note_number(note, r"every Ts = (\S+) s")) == plant.design.sample_time
        assert f"{plant.name}_real_t is {plant.design.precision};" in note
        if plant.design.input_limits is None:
            assert "Saturation:\n *   none in the controller" in note
        elif plant.is_mimo:             # one pair per input, named: "tau1 to [-25.0, 25.0]"
            saturation = " ".join(line.lstrip(" *") for line in
                                  note.split("Saturation:\n", 1)[1].split(" * Compile flags")[0].splitlines())
            for name, limits in zip(plant.inputs, plant.design.input_limits):
                low, high = (float(v) for v in _note_number(saturation, rf"\b{name} to \[([^\]]+)\]").split(","))
                assert (low, high) == tuple(limits)
        else:
            low, high = (float(v) for v in _note_number(note, r"clipped to \[([^\]]+)\]").split(","))
            assert (low, high) == tuple(plant.design.input_limits)
        for flag in ("-ffp-contract=off", "-ffast-math"):
            assert flag in note


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
def test_firmware_folder_builds_and_runs_on_the_host(firmware_folder, tmp_path):
    for folder in _folders(firmware_folder):
        name = folder.name
        executable = tmp_path / name
        _run([GCC, *STRICT_FLAGS, *HOST_EXTRA_FLAGS, str(folder / "main.c"), str(folder / f"{name}.c"),
              "-o", str(executable)])
        assert subprocess.run([str(executable)]).returncode == 0
        # the state size in the note is the compiler's sizeof
        probe = tmp_path / f"{name}_size.c"
        probe.write_text(f'#include <stdio.h>\n#include "{name}.h"\n'
                         f'int main(void) {{ printf("%u\\n", (unsigned)sizeof({name}_state_t)); return 0; }}\n')
        _run([GCC, "-std=c99", f"-I{folder}", str(probe), "-o", str(tmp_path / f"{name}_size")])
        size = _run([str(tmp_path / f"{name}_size")]).stdout.strip()
        note = (folder / "main.c").read_text()
        assert _note_number(note, r"owned by the caller, (\d+) bytes") == size


@needs_arm_eabi
def test_firmware_folder_compiles_for_the_cortex_m4f(firmware_folder, tmp_path):
    for folder in _folders(firmware_folder):
        name = folder.name
        for source in (folder / "main.c", folder / f"{name}.c"):
            _run([ARM_EABI["gcc"], *CORTEX_M4F_FLAGS, *STRICT_FLAGS, "-c", str(source),
                  "-o", str(tmp_path / f"{name}_{source.stem}.o")])
        # the state size in the note holds on ARM EABI too
        probe = tmp_path / f"{name}_size.c"
        probe.write_text(f'#include "{name}.h"\nchar probe_state[sizeof({name}_state_t)];\n')
        obj = tmp_path / f"{name}_size.o"
        _run([ARM_EABI["gcc"], *CORTEX_M4F_FLAGS, f"-I{folder}", "-c", str(probe), "-o", str(obj)])
        symbol = next(line for line in _run([ARM_EABI["nm"], "-S", str(obj)]).stdout.splitlines()
                      if line.endswith("probe_state"))
        note = (folder / "main.c").read_text()
        assert int(symbol.split()[1], 16) == int(_note_number(note, r"owned by the caller, (\d+) bytes"))


# ----------------------------------------------------------------------------------------
# A design that fails its checks: refused, unless --force (then the note says so).

FAILING_PLANT = """\
name: overconfident
states: [x1, x2]
inputs: [u]
outputs: [y]
f: [x2, 0]
g: [0, 1]
h: [x1]
design:
  sample_time: 0.001
  reference_model: {coefficients: [-4, -4]}
  tdc: {b_hat: 0.01, delay: 0.001}
  tdo: {gains: [-100, -2500], alpha: 0.8, delay: 0.001}
  precision: float
"""


def test_a_design_that_fails_its_checks_needs_force(tmp_path):
    plant = tmp_path / "overconfident.yaml"
    plant.write_text(FAILING_PLANT)
    refused = _package(tmp_path / "out", "--plants", str(plant))
    assert refused.returncode == 2
    assert f"{plant}:" in refused.stderr and "design" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert not (tmp_path / "out" / "overconfident").exists()
    forced = _package(tmp_path / "out", "--plants", str(plant), "--force")
    assert forced.returncode == 0, forced.stderr
    note = (tmp_path / "out" / "overconfident" / "main.c").read_text()
    assert "Design checks FAILED" in note and "b(x)/b_hat" in note


def test_precision_override(tmp_path):
    plant = tmp_path / "overconfident.yaml"
    plant.write_text(FAILING_PLANT)
    result = _package(tmp_path / "out", "--plants", str(plant), "--force", "--precision", "double")
    assert result.returncode == 0, result.stderr
    header = (tmp_path / "out" / "overconfident" / "overconfident.h").read_text()
    assert "typedef double overconfident_real_t;" in header
