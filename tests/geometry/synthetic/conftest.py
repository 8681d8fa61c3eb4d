"""Rendered sequences shared by the generator's tests (rendered once per session)."""

import pytest

from geometry.synthetic import render_sequence

SIZE = (128, 96)


@pytest.fixture(scope="session")
def lumen_seq():
    return render_sequence("lumen", frames=24, size=SIZE, seed=1, return_albedo=True)


@pytest.fixture(scope="session")
def surface_seq():
    return render_sequence("surface", frames=24, size=SIZE, seed=1, return_albedo=True)


@pytest.fixture(scope="session")
def seq_size():
    """(width, height) of ``lumen_seq`` and ``surface_seq``."""
    return SIZE
