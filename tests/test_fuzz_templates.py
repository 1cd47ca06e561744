"""User templates (--templates) fuzzed: whatever a template file holds, rendering it ends in text or in a
TemplateError naming the template (exit 2), never in another exception (exit 3), and no template reaches
Python internals: the sandbox refuses attribute access to dunder names.

Part of `make fuzz` (IOL_GEN_FUZZ=1 gives many more examples); a few examples in `make test`.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import jinja2
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from toolchain.design import make_design
from toolchain.errors import TemplateError
from toolchain.lower import lower
from toolchain.pipeline import load_and_analyze
from toolchain.render import render

from conftest import PLANTS

PLANT, ANALYSIS = load_and_analyze(PLANTS / "third_order_tuned.yaml")
SPEC = lower(make_design(PLANT, ANALYSIS.relative_degree, ANALYSIS.b_function(), "minimum_phase", force=True))

# pieces of Jinja2 syntax, so that examples reach the parser and the sandbox, not only plain text
PIECES = ["{{", "}}", "{%", "%}", "{#", "#}", " spec", ".name", "|upper", " for x in spec.constants ", "endfor",
          " if ", "endif", "__class__", "__mro__", "__subclasses__()", "__globals__", "[0]", "()", " 1/0 ",
          "range(10**9)", " include 'x' ", " import os ", "\n", "'", '"', "\\", "\x00", "\udcff", "é"]
TEMPLATE_TEXT = st.lists(st.one_of(st.sampled_from(PIECES), st.text(max_size=8)), max_size=12).map("".join)


@settings(max_examples=max(20, settings().max_examples // 5), suppress_health_check=[HealthCheck.too_slow])
@given(text=TEMPLATE_TEXT, raw=st.booleans())
@example(text="{{ spec.__class__.__mro__ }}", raw=False)
@example(text="{{ ().__class__.__base__.__subclasses__() }}", raw=False)
@example(text="{{ cycler.__init__.__globals__.os.popen('id').read() }}", raw=False)
@example(text="{% for i in range(10**9) %}{% endfor %}", raw=False)
def test_any_template_renders_or_is_a_template_error(text, raw):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "controller.c.jinja"
        path.write_bytes(text.encode("utf-8", "surrogateescape") if not raw
                         else text.encode("utf-8", "surrogatepass"))
        try:
            files = render(SPEC, Path(folder))
        except TemplateError as error:
            assert error.file and "controller.c.jinja" in str(error)
            return
        except jinja2.TemplateError as error:               # must have become a TemplateError
            raise AssertionError(f"a Jinja2 error escaped: {error!r}") from None
        assert set(files) == {f"{PLANT.name}.c", f"{PLANT.name}.h", f"{PLANT.name}.py"}
        assert "<class " not in files[f"{PLANT.name}.c"]     # nothing of Python's object model printed
