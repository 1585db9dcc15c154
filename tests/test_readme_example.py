"""The README's "Add your own fusion" example really works: extracted, run, and checked."""

import re
from pathlib import Path

import pytest
import torch

from fusions import registry

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> tuple[str, str]:
    text = README.read_text()
    section = text.split("## Add your own fusion", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)
    name = re.search(r'@register\("(\w+)"\)', code).group(1)
    return code, name


@pytest.fixture
def example_fusion():
    code, name = readme_example()
    exec(compile(code, str(README), "exec"), {"__name__": "readme_example"})  # our own README
    yield name
    registry.unregister(name)


def test_readme_example_registers_and_trains(example_fusion):
    import test_fusions as tf
    assert example_fusion in registry.list_fusions()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for pos_enc in ("sinusoidal", "learned", "none"):
            for sensor_enc in ("on", "off"):
                tf.check_builds_and_learns(example_fusion, pos_enc, sensor_enc)
        for toggle in tf.TOGGLES:
            tf.test_toggling_an_encoding_changes_the_output(example_fusion, toggle)
    finally:
        torch.set_num_threads(threads)
