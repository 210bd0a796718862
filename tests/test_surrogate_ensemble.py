"""A surrogate of several members: each member trained as it would be alone, F their mean, one model file,
keys unchanged for one member."""

import numpy as np
import pytest
import torch

from harmonicff.errors import UserError
from harmonicff.learning import TrainingRun, fit_on_arrays, split_indices, train_surrogate
from harmonicff.modelio import load_surrogate, save_model
from harmonicff.progress import SilentProgress
from harmonicff.recipes import load_recipe
from harmonicff.schemas import Network

from .conftest import PLANTS


def arrays(nf: int, n: int = 400, seed: int = 5):
    """A smooth nonlinear map of packed spectra, with a DC line for the linear part to find (not a time-invariant
    plant's: the networks here train without time-shift augmentation)."""
    rng = np.random.default_rng(seed)
    U = rng.normal(size=(n, nf)) * 0.1
    Y = np.tanh(U @ rng.normal(size=(nf, nf))) * 1e-2
    Y[:, 0] += 0.2 + 1.5 * U[:, 0]
    return U, Y


def small(members: int, seed: int = 0) -> Network:
    return Network(
        hidden=[16],
        activation="tanh",
        epochs=8,
        batch_size=32,
        lr=3e-3,
        patience=8,
        members=members,
        seed=seed,
        augment_time_shift=False,
    )


@pytest.mark.parametrize("plant", PLANTS)
def test_an_ensemble_is_the_mean_of_its_members_each_trained_as_it_would_be_alone(plant):
    rec, _ = load_recipe(plant, "quick")
    U, Y = arrays(rec.grid.n_features)
    tr, va, _ = split_indices(len(U), 0.1, 0.1, 0)
    run = TrainingRun(SilentProgress())
    ens, res = train_surrogate(U, Y, tr, va, small(3), run)
    alone = [train_surrogate(U, Y, tr, va, small(1, seed=k), run)[0] for k in range(3)]
    assert ens.members == 3 and all(m.members == 1 for m in alone)
    # member k is the network seed k gives alone, bit for bit; the first is the one-member surrogate
    nets = [ens.net, *ens.extra]
    for net, one in zip(nets, alone, strict=True):
        assert all(
            torch.equal(a, b) for a, b in zip(net.state_dict().values(), one.net.state_dict().values(), strict=True)
        )
    u = torch.as_tensor(U[:50])
    with torch.no_grad():
        mean = torch.stack([m(u) for m in alone]).mean(0)
        np.testing.assert_allclose(ens(u).numpy(), mean.numpy(), rtol=1e-12, atol=1e-15)
        assert not torch.allclose(alone[0](u), alone[1](u))  # members that differ: an ensemble, not copies
    assert res.epochs_run == 8 and len(res.history) == 8


def test_an_ensembles_test_error_is_below_its_first_members_alone_on_a_map_it_has_to_learn():
    """The point of an ensemble: where the data are thin, its members' errors partly average out, so four
    networks beat the first of them trained alone (the one-network surrogate)."""
    rec, _ = load_recipe("eha", "quick")
    U, Y = arrays(rec.grid.n_features, n=300)
    cfg = Network(
        hidden=[32, 32],
        activation="tanh",
        epochs=60,
        batch_size=32,
        lr=3e-3,
        patience=60,
        members=4,
        augment_time_shift=False,
    )
    run = TrainingRun(SilentProgress())
    ens = fit_on_arrays(U, Y, cfg, 1e3, "mm", run)
    first = fit_on_arrays(U, Y, cfg.model_copy(update={"members": 1}), 1e3, "mm", run)
    assert ens.metrics.test_mse < 0.8 * first.metrics.test_mse  # 0.110 against 0.179 when written


@pytest.mark.parametrize("plant", PLANTS)
def test_an_ensemble_model_file_loads_to_the_same_function(tmp_path, plant):
    rec, _ = load_recipe(plant, "quick")
    U, Y = arrays(rec.grid.n_features)
    tr, va, _ = split_indices(len(U), 0.1, 0.1, 0)
    ens, _ = train_surrogate(U, Y, tr, va, small(2), TrainingRun(SilentProgress()))
    cfg = {"n_features": U.shape[1], "hidden": [16], "activation": "tanh", "members": 2}
    save_model(tmp_path / "model.pt", "surrogate", cfg, ens)
    back, _ = load_surrogate(tmp_path / "model.pt")
    u = torch.as_tensor(U[:20])
    with torch.no_grad():
        assert torch.equal(back(u), ens(u)) and back.members == 2
    for bad in ("2", 0, 17, 2.0, None):  # a model file whose member count is not a count is refused
        save_model(tmp_path / "bad.pt", "surrogate", cfg | {"members": bad}, ens)
        with pytest.raises(UserError, match="ensemble members"):
            load_surrogate(tmp_path / "bad.pt")


def test_one_member_keeps_every_key_and_several_change_it():
    one = Network(hidden=[4]).model_dump(mode="json")
    assert "members" not in one and Network(hidden=[4], members=1).model_dump(mode="json") == one
    assert Network(hidden=[4], members=3).model_dump(mode="json") == one | {"members": 3}
    assert Network.model_validate(one | {"members": 3}).members == 3


def test_only_the_surrogate_can_be_an_ensemble():
    rec, _ = load_recipe("friction", "quick")
    with pytest.raises(UserError, match="only the surrogate can be an ensemble"):
        load_recipe("friction", "quick", {"generator": {"network": {"members": 2}}})
    assert load_recipe("friction", "quick", {"surrogate": {"members": 2}})[0].surrogate.members == 2
    with pytest.raises(UserError, match="members"):
        load_recipe("friction", "quick", {"surrogate": {"members": 0}})
