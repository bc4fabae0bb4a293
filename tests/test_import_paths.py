"""The old module paths keep importing after the moves into ``data/`` and ``certify/`` (issue 21, item 7)."""

from __future__ import annotations

import importlib

import pytest

MOVED = {
    "isps_torch.design": "isps_torch.data.design",
    "isps_torch.certificate": "isps_torch.certify.certificate",
    "isps_torch.region": "isps_torch.certify.region",
    "isps_torch.tube": "isps_torch.certify.tube",
}


@pytest.mark.parametrize("old, new", sorted(MOVED.items()))
def test_old_path_re_exports_every_public_name(old, new):
    shim, module = importlib.import_module(old), importlib.import_module(new)
    assert set(getattr(module, "__all__", shim.__all__)) <= set(shim.__all__)
    for name in shim.__all__:
        assert getattr(shim, name) is getattr(module, name), name


def test_private_helpers_stay_reachable_through_the_old_paths():
    import isps_torch.certify.region as region
    import isps_torch.region as old_region

    assert old_region._zeta_matrix is region._zeta_matrix
    with pytest.raises(AttributeError):
        old_region.no_such_name  # noqa: B018


def test_data_package_keeps_the_old_module_names():
    import isps_torch.data as data
    from isps_torch.data import design, files, sources

    assert data.load_measurements is files.load_measurements
    assert data.collect_data is sources.collect_data
    assert data.greedy_variance_design is design.greedy_variance_design
    for name in data.__all__:
        assert hasattr(data, name), name
