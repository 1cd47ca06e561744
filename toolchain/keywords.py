"""Design and simulation values changed by keyword: the key's path in the plant file below `design:` or
`simulation:`, dots written as underscores (`tdc_b_hat=8` sets `design.tdc.b_hat`), each checked as the plant
file's would be (toolchain.api's with_values, generate, simulate, verify, report and tune take them;
`iol-gen firmware --precision` is one).
"""
from __future__ import annotations

import difflib
from typing import Any

from .spec import PlantSpec, design_block, simulation_block, with_blocks

DESIGN_KEYS = ("sample_time", "reference_model.coefficients", "reference_model.poles", "reference_model.gain",
               "tdc.b_hat", "tdc.delay", "tdo.gains", "tdo.poles", "tdo.alpha", "tdo.delay", "input_limits",
               "precision", "check_region", "numdiff.cutoff", "pid.kp", "pid.ki", "pid.kd", "pid.cutoff")
SIMULATION_KEYS = ("duration", "initial_state", "reference.kind", "reference.value", "noise.kind",
                   "noise.amplitude", "noise.seed", "integrator", "substeps")
# keyword -> (block, key path in the block): tdc_b_hat -> ("design", "tdc.b_hat")
KEYWORDS = {path.replace(".", "_"): (block, path)
            for block, paths in (("design", DESIGN_KEYS), ("simulation", SIMULATION_KEYS)) for path in paths}
# keys of which a block holds exactly one: setting one removes the other
ALTERNATIVES = {"reference_model.coefficients": "reference_model.poles",
                "reference_model.poles": "reference_model.coefficients",
                "tdo.gains": "tdo.poles", "tdo.poles": "tdo.gains"}


def with_values(plant: PlantSpec, **values: Any) -> PlantSpec:
    """`plant` with design and simulation values changed by keyword (toolchain.api.with_values)."""
    if not values:
        return plant
    blocks = {"design": None if plant.design is None else design_block(plant.design),
              "simulation": None if plant.simulation is None else simulation_block(plant.simulation)}
    changed = []
    for keyword, value in values.items():
        if keyword not in KEYWORDS:
            raise TypeError(_unknown_keyword(keyword))
        block, path = KEYWORDS[keyword]
        if blocks[block] is None:
            raise plant.error(block, f"the plant has no {block} block for {keyword} to change; "
                                     f"write the block in the plant file (or the mapping of plant_from_dict)")
        *parents, leaf = path.split(".")
        node = blocks[block]
        for parent in parents:
            node = node.setdefault(parent, {})
        other = ALTERNATIVES.get(path)
        replaced = None if other is None or other.replace(".", "_") in values else other.split(".")[-1]
        for output_block, output_value in _per_output(plant, f"{block}.{'.'.join(parents)}", keyword, node, value):
            if output_value is None:
                output_block.pop(leaf, None)
            else:
                output_block[leaf] = output_value
                output_block.pop(replaced, None)
        changed.append(f"{block}.{path}")
    return with_blocks(plant, blocks["design"], blocks["simulation"], tuple(changed))


def _per_output(plant: PlantSpec, key: str, keyword: str, node: dict | list, value: Any) -> list[tuple[dict, Any]]:
    """(block, value) pairs to set: the one block, or, where a MIMO plant gives one block per output (a list
    under `key`), each output's block with its entry of `value`, a list of one value per output (None: all)."""
    if not isinstance(node, list):
        return [(node, value)]
    if value is None:
        return [(output_block, None) for output_block in node]
    if not isinstance(value, (list, tuple)) or len(value) != len(node):
        example = "" if isinstance(value, (list, tuple)) else f" (e.g. {keyword}={[value] * len(node)!r})"
        raise plant.error(key, f"is one block per output (a list of {len(node)}), so {keyword} is per output: give "
                               f"a list of {len(node)} values, output by output{example}; got {value!r}")
    return list(zip(node, value))


def _unknown_keyword(keyword: str) -> str:
    near = difflib.get_close_matches(keyword, KEYWORDS, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return (f"unknown keyword {keyword!r}{hint}; the design and simulation values are: "
            f"{', '.join(KEYWORDS)}")
