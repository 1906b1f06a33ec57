"""Constants shared by the host and the kernels have one source, the Python constants:
every program build gets them as -D defines (`opencl.shared_defines`), and the .cl files'
`#ifndef` fallbacks, which let a file build on its own, carry the same values. Each kernel
file's header comment lists every macro its preprocessor conditionals test."""

from __future__ import annotations

import re
from importlib.resources import files

import pytest

from birffd_cl.core import closed_form
from birffd_cl.engine import launch, opencl, raycast, stages, warpmap

CL_FILES = sorted(p.name for p in files("birffd_cl.kernels").iterdir() if p.name.endswith(".cl"))
FALLBACK = re.compile(
    r"^[ \t]*#[ \t]*ifndef[ \t]+(\w+)[ \t]*\n[ \t]*#[ \t]*define[ \t]+(\w+)"
    r"[ \t]+(.+?)[ \t]*\n[ \t]*#[ \t]*endif",
    re.M,
)
DEFINE = re.compile(r"^[ \t]*#[ \t]*define[ \t]+(\w+)", re.M)
CONDITIONAL = re.compile(r"^[ \t]*#[ \t]*(?:if|elif|ifdef|ifndef)\b(.*)$", re.M)


def source(name: str) -> str:
    return opencl.kernel_source(name)


def fallbacks(text: str) -> dict[str, str]:
    found = {}
    for guard, name, value in FALLBACK.findall(text):
        assert guard == name, f"#ifndef {guard} guards #define {name}"
        found[name] = value
    return found


def header(text: str) -> str:
    """The comment block a file opens with."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("//"):
            break
        lines.append(line[2:])
    return "\n".join(lines)


def conditional_macros(text: str) -> set[str]:
    """Every identifier a #if / #elif / #ifdef / #ifndef tests."""
    names = set()
    for expr in CONDITIONAL.findall(text):
        expr = expr.split("//", 1)[0]
        names |= set(re.findall(r"[A-Za-z_]\w*", expr)) - {"defined"}
    return names


def test_shared_defines_are_the_python_constants():
    shared = opencl.shared_defines()
    assert shared == {
        "PLANES_PER_AXIS": closed_form.PLANES_PER_AXIS,
        "BLOCK_SIZE": closed_form.BLOCK_SIZE,
        "PLANE_P": closed_form.PLANE_P,
        "PLANE_Q": closed_form.PLANE_Q,
        "PLANE_A0": closed_form.PLANE_A0,
        "PLANE_B0": closed_form.PLANE_B0,
        "PLANE_A1": closed_form.PLANE_A1,
        "PLANE_B1": closed_form.PLANE_B1,
        "INDEX_MAP_FLOATS": warpmap.INDEX_MAP_FLOATS,
        "STAGE_HEADER": warpmap.STAGE_HEADER,
        "LATTICE_SINGLE": stages.SINGLE,
        "LATTICE_PLANE": stages.PLANE,
        "LATTICE_COLUMN": stages.COLUMN,
        "REST_BLOCK": stages.REST_BLOCK,
        "CUBIC_PAD": launch.CUBIC_PAD,
        "VW": launch.ROW_LANES,
        "PREFILTER_LANES": launch.PREFILTER_LANES,
        "PREFILTER_RUN": launch.PREFILTER_RUN,
        **{name: getattr(raycast, name) for name in raycast.SHARED_NAMES},
    }
    for i, name in enumerate(closed_form.PLANE_NAMES):
        assert shared[f"PLANE_{name}"] == i
    modes = [shared[f"RENDER_{m.upper()}"] for m in raycast.MODES]
    assert modes == list(range(len(raycast.MODES)))  # RENDER_MODE is the mode's index
    assert closed_form.BLOCK_SIZE == 3 * 4 * closed_form.PLANES_PER_AXIS


def test_every_build_gets_the_shared_defines():
    options = opencl.build_options({"ORDER": 3})
    assert options[: len(opencl.DEFAULT_BUILD_OPTIONS)] == opencl.DEFAULT_BUILD_OPTIONS
    for name, value in opencl.shared_defines().items():
        assert options.count(f"-D{name}={value}") == 1
    assert "-DORDER=3" in options
    assert opencl.build_options({"CUBIC_PAD": launch.CUBIC_PAD}) == opencl.build_options()
    with pytest.raises(ValueError, match="CUBIC_PAD"):
        opencl.build_options({"CUBIC_PAD": 0})


def test_fallbacks_equal_the_python_values():
    shared = opencl.shared_defines()
    seen = set()
    for name in CL_FILES:
        for macro, value in fallbacks(source(name)).items():
            if macro in shared:
                assert int(value) == shared[macro], f"{name}: {macro} {value} != {shared[macro]}"
                seen.add(macro)
    assert seen == set(shared), f"shared defines without a fallback: {set(shared) - seen}"


def test_shared_constants_are_only_defined_as_fallbacks():
    """A bare #define of a shared name would clash with the host's value."""
    shared = opencl.shared_defines()
    for name in CL_FILES:
        text = source(name)
        defined = DEFINE.findall(text)
        for macro in set(defined) & set(shared):
            assert defined.count(macro) == 1 and macro in fallbacks(text), (
                f"{name} defines {macro} outside one #ifndef fallback"
            )


@pytest.mark.parametrize("name", CL_FILES)
def test_header_lists_every_conditional_macro(name):
    text = source(name)
    listed = set(re.findall(r"[A-Za-z_]\w*", header(text)))
    missing = conditional_macros(text) - listed
    assert not missing, f"{name}'s header comment does not list {sorted(missing)}"


@pytest.fixture(scope="module")
def rt():
    try:
        return opencl.get_runtime()
    except opencl.OpenCLUnavailableError as exc:
        pytest.skip(str(exc))


@pytest.mark.parametrize("program", sorted(opencl.PROGRAM_FILES))
def test_programs_build_on_their_fallbacks(rt, program):
    """No -D defines at all: every file still builds, on its #ifndef fallbacks."""
    import pyopencl as cl

    text = "\n".join(source(f) for f in opencl.PROGRAM_FILES[program])
    cl.Program(rt.context, text).build(options=list(opencl.DEFAULT_BUILD_OPTIONS))
