"""Fixtures for driver tests: the real drivers on the protocol simulators of one simulated cell."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from fakes.protocol_cell import QUICK, ProtocolCell, protocol_config


@pytest.fixture
def make_cell(tmp_path) -> Iterator[Callable[..., ProtocolCell]]:
    """Start a ProtocolCell with extra config overrides; every cell made is closed afterwards."""
    cells: list[ProtocolCell] = []

    def make(*overrides: str, connect: bool = True) -> ProtocolCell:
        config = protocol_config(tmp_path / f"laser{len(cells)}", [*QUICK, *overrides])
        cell = ProtocolCell(config, connect=connect)
        cells.append(cell)
        return cell.start()

    yield make
    for cell in cells:
        cell.close()


@pytest.fixture
def cell(make_cell) -> ProtocolCell:
    return make_cell()
