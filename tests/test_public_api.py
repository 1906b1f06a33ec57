"""The public API's shape: type hints on every public callable, the grid keywords shown in
`warp`'s and `jacobian_map`'s signatures, old flat module paths, and a lazy `warp_dask`."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import birffd_cl
from birffd_cl.engine.spec import GridKeywords, WarpSpec

EXTRA_CLASSES = (WarpSpec,)
"""Public classes reached from the API but not exported at the top level."""


def missing_hints(fn, name: str) -> list[str]:
    """`name(param)` for each unannotated parameter of `fn` (not `self`/`cls`) and `name ->`
    for a missing return annotation (not required of `__init__`)."""
    sig = inspect.signature(fn)
    out = [
        f"{name}({p.name})"
        for p in sig.parameters.values()
        if p.name not in ("self", "cls") and p.annotation is inspect.Parameter.empty
    ]
    if sig.return_annotation is inspect.Signature.empty and not name.endswith("__init__"):
        out.append(f"{name} ->")
    return out


def class_members(cls) -> list[tuple[str, object]]:
    """The public methods (and `__init__`, properties' getters) that `cls` defines itself."""
    found = []
    for attr, value in vars(cls).items():
        if attr.startswith("_") and attr != "__init__":
            continue
        if isinstance(value, staticmethod | classmethod):
            value = value.__func__
        if isinstance(value, property):
            value = value.fget
        if inspect.isfunction(value):
            found.append((f"{cls.__name__}.{attr}", value))
    return found


def public_callables() -> list[tuple[str, object]]:
    found = []
    for name in birffd_cl.__all__:
        obj = getattr(birffd_cl, name)
        if inspect.isclass(obj):
            found += class_members(obj)
        elif callable(obj):
            found.append((name, obj))
    for cls in EXTRA_CLASSES:
        found += class_members(cls)
    return found


def test_checker_finds_a_missing_hint():
    def bare(a, b: int = 1):
        return a

    class Thing:
        def method(self, x: int):
            return x

        @property
        def value(self):
            return 1

    assert missing_hints(bare, "bare") == ["bare(a)", "bare ->"]
    names = dict(class_members(Thing))
    assert missing_hints(names["Thing.method"], "m") == ["m ->"]
    assert missing_hints(names["Thing.value"], "v") == ["v ->"]


def test_public_api_is_annotated():
    items = public_callables()
    names = {n for n, _ in items}
    # the walk reaches functions, methods, class methods and properties
    assert {"warp", "solve", "BirationalFFD.inverse", "Grid.of", "Volume.shape"} <= names
    assert {"WarpSpec.build", "BoxLattice.__init__", "Chain.rest_box"} <= names
    problems = [p for name, fn in items for p in missing_hints(fn, name)]
    assert problems == []


def test_package_is_typed():
    assert (Path(birffd_cl.__file__).parent / "py.typed").is_file()


@pytest.mark.parametrize("fn", [birffd_cl.warp, birffd_cl.jacobian_map])
def test_grid_keywords_in_signature(fn):
    params = inspect.signature(fn).parameters
    for key in GridKeywords.__annotations__:
        assert params[key].kind is inspect.Parameter.KEYWORD_ONLY
        assert params[key].default is None
        assert params[key].annotation != inspect.Parameter.empty
    assert not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def test_unknown_keyword_refused():
    ffd = birffd_cl.BirationalFFD.identity(((0, 0, 0), (3, 3, 3)))
    vol = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(TypeError, match="warp\\(\\) got an unexpected keyword argument 'spacingg'"):
        birffd_cl.warp(vol, ffd, spacingg=1.0, backend="numpy")
    with pytest.raises(TypeError, match="jacobian_map\\(\\) .* 'order'"):
        birffd_cl.jacobian_map(vol, ffd, order=1, backend="numpy")


def test_grid_keywords_reach_the_warp():
    """Placement and output keywords given through `**grid` are the ones used."""
    ffd = birffd_cl.BirationalFFD.identity(((0, 0, 0), (7, 7, 7)))
    vol = np.arange(4 * 4 * 4, dtype=np.float32).reshape(4, 4, 4)
    stats = birffd_cl.WarpStats()
    out = birffd_cl.warp(
        vol, ffd, spacing=2.0, origin=(0.5, 0.5, 0.5), output_shape=(4, 4, 4),
        output_spacing=2.0, output_origin=(0.5, 0.5, 0.5), backend="numpy", stats=stats,
    )  # fmt: skip
    np.testing.assert_allclose(out, vol, atol=1e-9)
    np.testing.assert_allclose(stats.grid.spacing, 2.0)
    np.testing.assert_allclose(stats.details["input_grid"].origin, 0.5)
    jac = birffd_cl.jacobian_map((4, 4, 4), ffd, spacing=2.0, origin=0.5, backend="numpy")
    np.testing.assert_allclose(jac, 1.0, atol=1e-12)


@pytest.mark.parametrize("old", sorted(birffd_cl._MOVED))
def test_old_module_paths(old):
    module = importlib.import_module(f"birffd_cl.{old}")
    assert module is importlib.import_module(f"birffd_cl.{birffd_cl._MOVED[old]}.{old}")


def test_old_paths_keep_the_warp_function():
    import birffd_cl.warp  # noqa: F401 (the old module path)
    from birffd_cl.solver import solve
    from birffd_cl.warp import warp_volume

    assert callable(birffd_cl.warp) and inspect.isfunction(birffd_cl.warp)
    assert solve is birffd_cl.solve and warp_volume is birffd_cl.warp_volume


def test_warp_dask_is_lazy():
    code = (
        "import sys, birffd_cl\n"
        "assert 'dask' not in sys.modules and 'distributed' not in sys.modules\n"
        "from birffd_cl import warp_dask, warp_zarr\n"
        "from birffd_cl.apps import distributed\n"
        "assert warp_dask is distributed.warp_dask and warp_zarr is distributed.warp_zarr\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_command_texts_from_docstrings():
    """Each command's help is its `cmd_*` docstring's first line, the description the
    paragraphs before the examples, the epilog the examples (`add_command`)."""
    from birffd_cl.apps.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name in ("warp", "export-field", "info", "devices", "render", "demo", "batch", "bench"):
        parser = sub.choices[name]
        doc = inspect.cleandoc(parser.get_default("func").__doc__)
        assert helps[name] == doc.splitlines()[0]
        assert parser.description and "example" not in parser.description.split("\n\n")[-1]
        assert parser.epilog.startswith("example") and f"birffd {name}" in parser.epilog
        assert doc.endswith(parser.epilog) and parser.description in doc
    batch = sub.choices["batch"]
    assert batch.epilog.startswith("example jobs.toml:") and "\n\nexamples:\n" in batch.epilog
    assert sub.choices["warp"].description.startswith("Warp INPUT through")
