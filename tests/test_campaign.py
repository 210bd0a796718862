"""acquire --budget: a sequential campaign on a rig. It stays inside its rig-time budget, its artifact is
exactly its rounds' recordings, it resumes after kill -9 without replaying anything the rig recorded, a
faulty rig is an error that keeps the rounds, and the prior model is what the first round is built on."""

import json
import shlex
import signal
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from harmonicff.adapters import RIG_JSON, CommandAdapter, virtual_adapter
from harmonicff.cli_options import duration_s
from harmonicff.errors import IntegrityError, UserError
from harmonicff.modelio import load_surrogate
from harmonicff.pipeline.campaign import campaign_folder, campaign_plan, round_size, run_campaign
from harmonicff.pipeline.common import open_zarr
from harmonicff.pipeline.excite import feature_table
from harmonicff.recipes import load_recipe
from harmonicff.schemas import Campaign, Recipe
from harmonicff.sequential import cap_to_excitation, start_design
from harmonicff.spectral import bin_amplitudes
from harmonicff.store import Store, canonical_json
from tests.conftest import REPO, cli
from tests.test_refine_export import peak_of

BUDGET = {"friction": 500.0, "eha": 80.0}  # quick scale: ~12 + ~80 signals
PLAN = {"rounds": 1}


def quick(kind):
    return load_recipe(kind, "quick", {})


def rig_wrapper(tmp_path, body: str) -> str:
    """A rig command that logs each folder it is asked to play, then runs `body` (python) with `folder`
    and `play()` (the virtual rig) in scope: a test's stand-in for a user's rig script."""
    script = tmp_path / "rig.py"
    script.write_text(
        "import os, signal, sys\n"
        "from pathlib import Path\n"
        "from harmonicff.rig_process import main\n"
        "folder = Path(sys.argv[1])\n"
        f"with open({str(tmp_path / 'plays.log')!r}, 'a') as f:\n"
        "    f.write(folder.name + '\\n')\n"
        "def play():\n"
        "    assert main([str(folder), '--snr', '30', '--chains', '16']) == 0\n" + body
    )
    return shlex.join([sys.executable, str(script), "{folder}"])


def plays(tmp_path) -> list[str]:
    log = tmp_path / "plays.log"
    return log.read_text().split() if log.exists() else []


@pytest.mark.parametrize("kind", ["friction", pytest.param("eha", marks=pytest.mark.slow)])
def test_a_campaign_stays_in_budget_and_its_artifact_is_its_rounds(kind, tmp_path):
    rec, scale = quick(kind)
    store = Store(tmp_path / "store")
    plan = Campaign(budget_s=BUDGET[kind], **PLAN)
    res = run_campaign(rec, store, virtual_adapter(snr_db=30.0, chains=16), plan, scale=scale)
    m = res.campaign.metrics
    imports = [store.resolve(r.import_key, "import") for r in res.rounds]
    # the rig's clock, summed over the rounds as each import recorded it, and inside the budget
    assert m.rig_seconds == sum(i.manifest["rig"]["rig_seconds"] for i in imports) <= plan.budget_s
    assert m.rounds == len(res.rounds) >= 2 and m.signals == sum(i.manifest["metrics"]["signals"] for i in imports)
    # the campaign's data are its rounds' recordings, bit for bit, in round order
    data = open_zarr(res.campaign.artifact)
    for name in ("u", "y", "converged", "rejected"):
        assert np.array_equal(data[name][:], np.concatenate([open_zarr(i)[name][:] for i in imports]))
    assert np.array_equal(data["round"][:], np.repeat(np.arange(m.rounds), m.round_signals))
    # its coordinates are made anew from the grid, not copied round by round
    assert data["u"].attrs["coordinates"] == "t_s"
    assert data["bin_frequency_hz"][:].tolist() == [k * rec.grid.f0_hz for k in rec.grid.bins]
    # the surrogate is trained on exactly the usable recordings, through spectra
    assert res.spectra.metrics.usable == m.usable == res.surrogate.metrics.signals_used
    assert res.surrogate.artifact.manifest["parents"] == {"spectra": res.spectra.artifact.key}
    # round 0 is space-filling; every later round is near G's inputs with the explore share, and the
    # earlier rounds' ensemble was measured on it before training on it
    assert m.new_data_mse[0] is None and all(e is not None and e > 0 for e in m.new_data_mse[1:])
    for r in res.rounds[1:]:
        assert r.explored == round(r.signals * plan.explore_fraction) and r.targeted == r.signals - r.explored
    assert res.campaign.artifact.manifest["rig"]["adapter"] == "virtual"


@pytest.mark.parametrize(
    "when",
    [  # slow, ~60-90 s each; the default run keeps a rig's fault mid-campaign and its resume
        pytest.param("after the rig recorded", marks=pytest.mark.slow),
        pytest.param("before the rig played", marks=pytest.mark.slow),
        pytest.param("after the rig recorded, resumed with another thread count", marks=pytest.mark.slow),
    ],
)
def test_a_campaign_killed_mid_round_resumes_and_replays_nothing(tmp_path, when):
    """kill -9 of harmonicff while the rig plays round 1: once after the rig wrote its recordings, once
    before it played anything. The rerun plays each round exactly once, and ends where an uninterrupted
    campaign ends (the same surrogate key: the same proposals, recordings and rounds), also when the rerun
    starts with another torch thread count than the killed run had (the CLI takes the cores free)."""
    kill = "    play()\n" if when.startswith("after the rig recorded") else ""
    threads = {"OMP_NUM_THREADS": "2"} if when.endswith("thread count") else None
    resumed_threads = {"OMP_NUM_THREADS": "1"} if threads else None
    body = (
        "marker = folder.parent / 'killed'\n"
        "if folder.name == 'round_001' and not marker.exists():\n"
        "    marker.write_text('')\n" + kill + "    os.kill(os.getppid(), signal.SIGKILL)\n"
        "    raise SystemExit(0)\n"
        "play()\n"
    )
    command = rig_wrapper(tmp_path, body)
    args = ["acquire", "--plant", "friction", "--scale", "quick", "--rig", "command", "--rig-command", command]
    args += ["--budget", "500s", "--rounds", "1", "--quiet"]
    store = tmp_path / "store"
    killed = cli(*args, store=store, env=threads)
    assert killed.returncode == -signal.SIGKILL
    proposal = next(store.glob("campaigns/*/round_001/inputs.zarr"))
    before = {p.name: p.read_bytes() for p in proposal.rglob("*") if p.is_file()}
    done = cli(*args, store=store, check=0, env=resumed_threads)
    # after the rig recorded, round 1 is imported, not played again; before it played, the rig was asked
    # twice for round 1 and recorded it once. Every round of the campaign was played, once.
    rounds = sorted(p.name for p in store.glob("campaigns/*/round_*"))
    asked = Counter(plays(tmp_path))
    assert len(rounds) >= 2 and asked == {
        r: 1 + (r == "round_001" and not when.startswith("after the rig recorded")) for r in rounds
    }
    assert {p.name: p.read_bytes() for p in proposal.rglob("*") if p.is_file()} == before  # played as proposed
    if when == "before the rig played":
        return
    (tmp_path / "clean").mkdir()
    plain = rig_wrapper(tmp_path / "clean", "play()\n")
    clean = cli(*[plain if a == command else a for a in args], store=tmp_path / "clean" / "store", check=0, env=threads)
    assert clean.stdout.split()[-1] == done.stdout.split()[-1]
    # and every round's record, the error the earlier rounds' ensemble made on it included, bit for bit
    # (the resumed run trained that ensemble again: the killed run's was lost with it)
    records = [
        [json.loads(p.read_text()) for p in sorted(s.glob("campaigns/*/round_*/round.json"))]
        for s in (store, tmp_path / "clean" / "store")
    ]
    assert [r["new_data_mse"] for r in records[0]] == [r["new_data_mse"] for r in records[1]]


def test_a_rig_that_fails_or_lies_mid_campaign_is_an_error_and_the_rounds_stay(tmp_path):
    body = (
        "if folder.name == 'round_001':\n"
        "    play()\n"
        "    lie = {'format': 'harmonicff-rig-run/1', 'rig_seconds': -5, 'signals': 1}\n"
        "    (folder / 'rig.json').write_text(__import__('json').dumps(lie))\n"
        "    raise SystemExit(0)\n"
        "play()\n"
    )
    rec, scale = quick("friction")
    store = Store(tmp_path / "store")
    plan = Campaign(budget_s=BUDGET["friction"], **PLAN)
    with pytest.raises(UserError, match=r"campaign round 1: .*rig_seconds.*Rounds 0..0 are kept.*remove .*rig.json"):
        run_campaign(rec, store, CommandAdapter(rig_wrapper(tmp_path, body)), plan, scale=scale)
    kept = store.artifacts("campaign")
    assert len(kept) == 1 and kept[0].manifest["metrics"]["rounds"] == 1
    assert cli("verify", "--all", store=store.root).returncode == 0
    slow = rig_wrapper(tmp_path, "import time\nif folder.name == 'round_001':\n    time.sleep(30)\nplay()\n")
    (next(store.root.glob("campaigns/*/round_001")) / RIG_JSON).unlink()
    with pytest.raises(UserError, match="campaign round 1: .*did not finish within 2 s"):
        run_campaign(rec, store, CommandAdapter(slow, timeout_s=2), plan, scale=scale)
    assert plays(tmp_path).count("round_000") == 1  # round 0 was never played again
    # a round's own record edited into something else: an integrity error naming it, not a crash
    record = next(store.root.glob("campaigns/*/round_000/round.json"))
    record.write_text(json.dumps({**json.loads(record.read_text()), "new_data_mse": "low"}))
    with pytest.raises(IntegrityError, match="round_000/round.json: new_data_mse"):
        run_campaign(rec, store, CommandAdapter(slow, timeout_s=2), plan, scale=scale)
    # a round whose recordings name another rig (a folder copied between rigs): refused, not imported
    played = record.parent / "played_by.json"
    played.write_text(json.dumps({**json.loads(played.read_text()), "rig": {"adapter": "command", "command": "x"}}))
    with pytest.raises(UserError, match=r"campaign round 0: .*on another rig .*does not mix rigs"):
        run_campaign(rec, store, CommandAdapter(slow, timeout_s=2), plan, scale=scale)
    assert plays(tmp_path).count("round_000") == 1


@pytest.mark.slow  # 22-28 s; the default run stays under 10 minutes
def test_an_ensemble_asked_of_a_campaign_already_played_refits_only_the_final_surrogate(tmp_path):
    """surrogate.members changes no round: the same campaign with a surrogate of 2 plays nothing, imports
    nothing and keeps the campaign's and the spectra's keys; only the final surrogate is new, an ensemble
    trained on the same spectra."""
    rec, scale = quick("friction")
    store = Store(tmp_path / "store")
    plan = Campaign(budget_s=BUDGET["friction"], **PLAN)
    adapter = CommandAdapter(rig_wrapper(tmp_path, "play()\n"))
    one = run_campaign(rec, store, adapter, plan, scale=scale)
    played, imports = plays(tmp_path), len(store.artifacts("import"))
    pair, _ = load_recipe("friction", "quick", {"surrogate": {"members": 2}})
    two = run_campaign(pair, store, adapter, plan, scale=scale)
    assert plays(tmp_path) == played and len(played) == one.campaign.metrics.rounds >= 2  # nothing replayed
    assert len(store.artifacts("import")) == imports  # nothing imported again
    assert (
        two.campaign.artifact.key == one.campaign.artifact.key and two.spectra.artifact.key == one.spectra.artifact.key
    )
    assert [r.import_key for r in two.rounds] == [r.import_key for r in one.rounds]
    assert two.surrogate.artifact.key != one.surrogate.artifact.key
    assert two.surrogate.artifact.manifest["parents"] == {"spectra": one.spectra.artifact.key}
    single, _ = load_surrogate(one.surrogate.artifact.file("model.pt"))
    ensemble, _ = load_surrogate(two.surrogate.artifact.file("model.pt"))
    assert single.members == 1 and ensemble.members == 2
    # its first member is the one-network surrogate, bit for bit: same data, same split, same seed
    pairs = zip(ensemble.net.state_dict().values(), single.net.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)


@pytest.mark.slow  # 25 s: a prior simulated, pre-trained, then a campaign
def test_with_a_prior_the_first_round_is_g_of_the_rough_model_and_the_surrogate_is_fine_tuned(tmp_path):
    rec, scale = quick("friction")
    store = Store(tmp_path / "store")
    rough = {"a1": rec.plant.a1 * 1.2, "a2": rec.plant.a2 * 0.8}
    plan = campaign_plan(BUDGET["friction"], rounds=1, prior_params=rough, prior_samples=400)
    res = run_campaign(rec, store, virtual_adapter(snr_db=30.0, chains=16), plan, scale=scale)
    assert res.prior is not None
    assert {k: res.prior.artifact.manifest["recipe"]["plant"][k] for k in rough} == rough
    assert res.campaign.artifact.manifest["recipe"]["plant"]["a1"] == rec.plant.a1  # the rig is the true plant
    assert res.rounds[0].targeted > 0 and res.rounds[0].explored == round(res.rounds[0].signals * plan.explore_fraction)
    assert res.surrogate.artifact.manifest["config"]["prior"] == res.prior.artifact.key
    # fine-tuned from the prior: the prior's linear part and scales are kept, the weights moved
    prior, _ = load_surrogate(res.prior.artifact.file("model.pt"))
    tuned, _ = load_surrogate(res.surrogate.artifact.file("model.pt"))
    assert tuned.bla.gain.equal(prior.bla.gain) and tuned.x_std.std.equal(prior.x_std.std)
    assert not tuned.net[0].weight.equal(prior.net[0].weight)


@pytest.mark.slow  # 60 s: two priors simulated and pre-trained, a calibration, a campaign, its resume
def test_a_calibrated_prior_is_fitted_to_round_0_and_a_resume_fits_nothing(tmp_path, monkeypatch):
    """calibrate_prior: after round 0 the prior's rough parameters are fitted to its recordings and the
    prior is pre-trained again on the fitted model; the rounds after and the final surrogate start from
    it. The virtual rig plays the recipe's plant, so the fit must land nearer it than the rough values.
    The same command again reads calibration.json back: nothing is fitted or played again."""
    import harmonicff.calibration

    rec, scale = quick("friction")
    store = Store(tmp_path / "store")
    true = {"a1": rec.plant.a1, "a2": rec.plant.a2}
    rough = {"a1": true["a1"] * 1.2, "a2": true["a2"] * 0.8}
    plan = campaign_plan(BUDGET["friction"], rounds=2, prior_params=rough, prior_samples=400, calibrate_prior=True)
    rig = virtual_adapter(snr_db=30.0, chains=16)
    res = run_campaign(rec, store, rig, plan, scale=scale)
    cal = res.calibration
    assert cal is not None and cal["start"] == rough and cal["rms_fitted"] < cal["rms_start"]
    for n in rough:  # nearer the rig's value than the rough one, in ratio
        assert abs(np.log(cal["params"][n] / true[n])) < abs(np.log(rough[n] / true[n])), (n, cal["params"][n], true[n])
    # the prior the rounds after round 0 and the final surrogate fine-tune from is the fitted model's
    assert {k: res.prior.artifact.manifest["recipe"]["plant"][k] for k in rough} == cal["params"]
    assert res.surrogate.artifact.manifest["config"]["prior"] == res.prior.artifact.key
    assert res.campaign.metrics.calibration == cal and res.rounds[1].targeted > 0
    # the rig is the model's structure: the fit explains round 0 to what its noise alone leaves
    assert 0 < cal["rms_noise"] and cal["rms_fitted"] <= 1.2 * cal["rms_noise"], cal
    # resumed: read back, the same prior and surrogate, nothing played or fitted
    played = plays_of(store)

    def no_fit(*a, **k):
        raise AssertionError("a resumed campaign fitted the calibration again")

    monkeypatch.setattr(harmonicff.calibration, "calibrate_plant", no_fit)
    again = run_campaign(rec, store, rig, plan, scale=scale)
    assert again.calibration == cal and again.prior.artifact.key == res.prior.artifact.key
    assert again.surrogate.artifact.key == res.surrogate.artifact.key and plays_of(store) == played
    # a fine-tune rate asked of it afterwards: the same rounds and prior, only the final surrogate refitted
    slower = plan.model_copy(update={"fine_tune_lr": rec.surrogate.lr / 10})
    tuned = run_campaign(rec, store, rig, slower, scale=scale)
    assert plays_of(store) == played and tuned.campaign.artifact.key == res.campaign.artifact.key
    assert tuned.surrogate.artifact.key != res.surrogate.artifact.key
    assert tuned.surrogate.artifact.manifest["config"]["network"]["lr"] == rec.surrogate.lr / 10
    assert tuned.surrogate.artifact.manifest["config"]["prior"] == res.prior.artifact.key
    # no fine-tune at all: the final surrogate is the calibrated prior's network, bit for bit, measured on
    # the campaign's recordings
    kept = run_campaign(rec, store, rig, plan.model_copy(update={"fine_tune_epochs": 0}), scale=scale)
    assert plays_of(store) == played and kept.surrogate.metrics.epochs_run == 0
    prior_model, _ = load_surrogate(res.prior.artifact.file("model.pt"))
    kept_model, payload = load_surrogate(kept.surrogate.artifact.file("model.pt"))
    pairs = zip(prior_model.state_dict().values(), kept_model.state_dict().values(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    assert kept.surrogate.metrics.signals_used == kept.spectra.metrics.usable and kept.surrogate.metrics.test_mse > 0
    # a calibration.json edited into another fit is an integrity error naming it, not another prior
    path = next((store.root / "campaigns").glob("*")) / "calibration.json"
    raw = json.loads(path.read_text())
    raw["params"]["a1"] = rough["a1"] * 5
    path.write_text(json.dumps(raw))
    with pytest.raises(IntegrityError, match="outside the fit's bounds"):
        run_campaign(rec, store, rig, plan, scale=scale)


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_a_calibrated_campaign_trains_its_rough_prior_at_its_own_size(kind, tmp_path, monkeypatch):
    """rough_prior_samples, rough_prior_epochs: the prior that proposes round 0 of a calibrated campaign is
    simulated and pre-trained at its own size; the calibrated prior that replaces it after round 0 at the
    plan's prior_samples and prior_epochs. Left out of the key when not set (a campaign planned before
    they existed keeps its folder) and when there is no calibration (they size nothing then)."""
    import harmonicff.pipeline.campaign as campaign
    from harmonicff.pipeline.campaign import plan_config

    rec, scale = quick(kind)
    name = {"friction": "a1", "eha": "P_s"}[kind]
    rough = {name: 1.2 * float(getattr(rec.plant, name))}
    sizes = {"rough_prior_samples": 120, "rough_prior_epochs": 3}
    plan = campaign_plan(
        BUDGET[kind], rounds=2, prior_params=rough, prior_samples=150, prior_epochs=4, calibrate_prior=True, **sizes
    )
    real, trained = campaign._prior_surrogate, []

    class Calibrated(Exception):
        pass

    def recording(recipe, p, store, scale, progress, option="--prior-samples"):
        trained.append((p.prior_samples, p.prior_epochs, dict(p.prior_params), option))
        if len(trained) > 1:  # the calibrated prior: what it would be trained at is all this test asks
            raise Calibrated
        res = real(recipe, p, store, scale, progress, option)
        trained[-1] += (res.metrics.signals_used + res.metrics.excluded, res.metrics.epochs_run)
        return res

    fitted = {name: 1.05 * float(getattr(rec.plant, name))}
    monkeypatch.setattr(campaign, "_prior_surrogate", recording)
    monkeypatch.setattr(campaign, "_calibration", lambda *a, **k: {"params": fitted})
    with pytest.raises(Calibrated):
        run_campaign(rec, Store(tmp_path), virtual_adapter(snr_db=30.0, chains=4), plan, scale=scale)
    assert trained == [(120, 3, rough, "--rough-prior-samples", 120, 3), (150, 4, fitted, "--prior-samples")], trained
    assert plan_config(plan)["rough_prior_samples"] == 120 and plan_config(plan)["rough_prior_epochs"] == 3
    bare = Campaign(budget_s=100.0, prior_params=rough, prior_samples=150, calibrate_prior=True)
    assert "rough_prior_samples" not in plan_config(bare) and "rough_prior_epochs" not in plan_config(bare)
    own = bare.model_copy(update={"rough_prior_samples": 150, "rough_prior_epochs": bare.prior_epochs})
    assert plan_config(own) == plan_config(bare)  # the prior's own size named: the same campaign
    unused = bare.model_copy(update={"calibrate_prior": False, **sizes})
    assert plan_config(unused) == plan_config(bare.model_copy(update={"calibrate_prior": False}))
    assert campaign.rough_prior_plan(unused) == unused
    with pytest.raises(UserError, match="--rough-prior-samples sizes the rough prior that a calibration replaces"):
        campaign_plan(100.0, prior_params=rough, prior_samples=150, rough_prior_samples=120)


def plays_of(store: Store) -> dict[str, int]:
    """Each round's rig.json and the nanosecond it was last written: a replayed round rewrites it."""
    return {str(p): p.stat().st_mtime_ns for p in sorted((store.root / "campaigns").glob("*/round_*/" + RIG_JSON))}


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_a_prior_of_several_networks_starts_each_member_from_its_own(kind, monkeypatch):
    """prior_members: member k of an ensemble fine-tuned from a prior starts from the prior's member k, the
    first where the prior has fewer (a one-network prior starts them all from one, as before); the plan's
    key records prior_members only when it is not one."""
    from harmonicff import learning, sequential
    from harmonicff.pipeline.campaign import plan_config
    from harmonicff.progress import SilentProgress

    rec, _ = quick(kind)
    U = start_design(rec, 60, seed=2)
    Y = 0.5 * U + 0.1 * U**2  # any smooth map: only where training starts is asserted
    cfg = rec.surrogate.model_copy(update={"members": 3, "epochs": 2, "patience": 2, "test_fraction": 0.0})
    tr, va, _ = learning.split_indices(len(U), cfg.val_fraction, 0.0, cfg.seed)
    prior, _ = learning.train_surrogate(U, Y, tr, va, cfg, learning.TrainingRun(SilentProgress()))
    state = prior.state_dict()
    starts = []
    real = sequential.train_surrogate

    def recording(U, Y, tr, va, cfg, run):
        starts.append(run.init_state)
        return real(U, Y, tr, va, cfg, run)

    monkeypatch.setattr(sequential, "train_surrogate", recording)
    sequential.train_ensemble(U, Y, rec, 4, 0, state, epochs=1)
    nets = [prior.net, *prior.extra]
    for k, start in enumerate(starts):  # the fourth member: the prior has three, so the first's
        own = nets[k if k < 3 else 0].state_dict()
        assert all(torch.equal(start["net." + n], v) for n, v in own.items())
        assert torch.equal(start["bla.gain"], state["bla.gain"])
    assert not torch.equal(starts[0]["net.0.weight"], starts[1]["net.0.weight"])
    single = learning.member_state(learning.member_state(state, 0), 2)  # one network: every member from it
    assert all(torch.equal(single[n], v) for n, v in learning.member_state(state, 0).items())
    assert "prior_members" not in plan_config(Campaign(budget_s=100.0))
    assert plan_config(Campaign(budget_s=100.0, prior_samples=10, prior_members=4))["prior_members"] == 4
    assert plan_config(Campaign(budget_s=100.0, prior_members=4)) == plan_config(Campaign(budget_s=100.0))


def test_proposals_are_capped_into_the_excitation_ranges_and_counted():
    rec, _ = quick("friction")
    top = rec.excitation.ac_amplitude[1]
    f = start_design(rec, 50, seed=3)
    f[:10, 1:] *= 3.0  # ten proposals beyond the declared amplitude range
    out, capped = cap_to_excitation(f, rec)
    assert capped == int((bin_amplitudes(f)[:, 1:] > top).any(axis=1).sum()) >= 1
    amp = bin_amplitudes(out)[:, 1:]
    assert amp.max() <= top * (1 + 1e-12)
    inside = ~(bin_amplitudes(f)[:, 1:] > top).any(axis=1)
    assert np.array_equal(out[inside], f[inside])  # what was inside is untouched, bit for bit
    # a capped bin keeps its phase and lands exactly on the range's top
    over = bin_amplitudes(f)[:, 1:] > top
    assert np.allclose(amp[over], top, rtol=1e-12)


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_what_a_campaign_plays_stays_under_the_actuator_limit_between_samples(kind):
    """generator.peak_input_limit was looked for on 16 (H + 1) samples a period, so capped proposals
    reached 1.2 % (friction) and 1.4 % (EHA) past the limit between them, and the space-filling start was
    not held to it at all. Round 0 and the proposals now keep the true peak under it, counted."""
    from harmonicff.pipeline.campaign import _proposal

    rec, _ = load_recipe(kind, "rig", {})
    H = rec.grid.harmonics
    free = start_design(rec, 400, seed=0)
    limit = 0.5 * float(np.median(peak_of(free, H)))
    rec = rec.model_copy(update={"generator": rec.generator.model_copy(update={"peak_input_limit": limit})})
    out, capped = cap_to_excitation(free, rec)
    over = peak_of(free, H) > limit
    assert capped >= over.sum() > 100 and peak_of(out, H).max() <= limit
    # nothing it scaled is scaled by more than the sampled peak's margin of 0.12 % beyond need
    assert peak_of(out[over], H).min() >= limit * (1 - 1.3e-3)
    plan = Campaign(budget_s=100.0)
    _, start = _proposal(rec, plan, 0, 400, [], None, None, 1.0, None)
    played = start_design(rec, 400, seed=rec.excitation.seed + 1 + plan.seed)
    assert start.capped == (peak_of(played, H) > limit * (1 - 1.3e-3)).sum() > 100
    assert peak_of(start.features, H).max() <= limit


def test_a_design_beyond_the_actuator_limit_is_refused_before_anything_is_written(tmp_path):
    """excite (and acquire, which exports the same way) had the rig play the recipe's design whatever
    generator.peak_input_limit said; now a design crossing the limit is exit 2 and an empty folder."""
    rec, _ = quick("friction")
    design = start_design(rec, rec.excitation.samples, seed=rec.excitation.seed)
    peak = float(peak_of(design, rec.grid.harmonics).max())
    recipe = tmp_path / "r.toml"
    text = (REPO / "stages" / "friction.toml").read_text()
    assert "[generator]\n" in text
    recipe.write_text(text.replace("[generator]\n", f"[generator]\npeak_input_limit = {0.5 * peak!r}\n", 1))
    r = cli("excite", "--plant-spec", str(recipe), "--scale", "quick", "--export", str(tmp_path / "x"))
    assert r.returncode == 2 and "beyond generator.peak_input_limit" in r.stderr, r.stderr
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())
    recipe.write_text(text.replace("[generator]\n", f"[generator]\npeak_input_limit = {1.01 * peak!r}\n", 1))
    r = cli("excite", "--plant-spec", str(recipe), "--scale", "quick", "--export", str(tmp_path / "y"))
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_the_design_table_of_arbitrary_inputs_rebuilds_them(kind):
    """design.csv of a campaign round: active bins, amplitudes and phases that excitation.Design turns
    back into the same packed inputs."""
    from harmonicff.excitation import Design

    rec, _ = quick(kind)
    f = start_design(rec, 40, seed=5)
    t = feature_table(f, rec.grid.bins)
    cols = lambda what: np.stack([t[f"{what}_{k}"] for k in rec.grid.bins], axis=1)  # noqa: E731
    d = Design(np.array(rec.grid.bins), t["combination"], [], cols("active") > 0, cols("amplitude"), cols("phase_rad"))
    assert np.allclose(d.features(rec.grid.harmonics), f, atol=1e-15)


def test_round_sizes_split_the_budget():
    plan = Campaign(budget_s=1000.0, rounds=4, start_fraction=0.3)
    assert round_size(0, plan, 0.0, 3.0) == int(0.95 * 300 / 3)
    assert round_size(1, plan, 280.0, 4.0) == int(0.95 * 720 / 3 / 4)  # an equal share of what is left
    assert round_size(3, plan, 600.0, 4.0) == int(0.95 * 0.75 * 400 / 4)  # the last planned: 3/4 of it
    assert round_size(4, plan, 900.0, 4.0) == int(0.95 * 100 / 4)  # a top-up: the rest
    assert round_size(4, plan, 900.0, 4.0, like_last=False) == int(0.95 * 0.75 * 100 / 4)  # unlike: 3/4
    assert round_size(2, plan, 1200.0, 4.0) == 0  # overspent: nothing more


@pytest.mark.parametrize(
    ("text", "seconds"), [("1h", 3600), ("15min", 900), ("90s", 90), ("2.5h", 9000), ("600", 600), ("1 d", 86400)]
)
def test_budgets_are_read_with_their_unit(text, seconds):
    assert duration_s(text) == seconds


@pytest.mark.parametrize("text", ["", "h", "-1h", "0", "1 fortnight", "nan", "infh", "1e400s"])
def test_a_budget_that_is_not_a_duration_is_refused(text):
    with pytest.raises(UserError, match="--budget"):
        duration_s(text)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--budget", "soon"], "--budget"),
        (["--budget", "1h", "--rounds", "0"], "rounds"),
        (["--budget", "1h", "--prior-param", "a1=3"], "--prior-samples"),
        (["--prior-samples", "100"], "give --budget"),
        (["--budget", "1h", "--rig", "opcua"], "--endpoint"),
        (["--budget", "1h", "--rig-command", "x"], "--rig command"),
        (
            ["--budget", "1h", "--rig", "command", "--rig-command", "x {folder}", "--snr", "20"],
            "--snr sets the virtual",
        ),
        (["--rig", "opcua", "--endpoint", "opc.tcp://127.0.0.1:1", "--snr", "40"], "--snr sets the virtual"),
        (["--budget", "1h", "--prior-param", "nope=3", "--prior-samples", "10"], "unknown plant parameter"),
        # the messages name the option typed, not refine's --plant-param
        (["--budget", "1h", "--prior-param", "a1=abc", "--prior-samples", "10"], "--prior-param 'a1=abc': give"),
        (["--budget", "1h", "--prior-param", "a1=-5", "--prior-samples", "10"], "--prior-param: invalid recipe"),
        # 3 of 10 prior signals do not settle on this rough model: the surrogate's message named no prior option
        (["--budget", "1h", "--prior-param", "a1=1", "--prior-samples", "10"], "usable (the rest did not settle"),
        (["--budget", "30s"], "fewer than 10 signals"),
        (["--budget", "1h", "--start-fraction", "0"], "start_fraction: Input should be greater than 0"),
        (["--budget", "1h", "--start-fraction", "1.5"], "start_fraction: Input should be less than or equal to 1"),
        (["--start-fraction", "0.5"], "give --budget"),
        (["--calibrate-prior"], "give --budget"),
        (["--fine-tune-lr", "1e-4"], "give --budget"),
        (["--budget", "1h", "--fine-tune-lr", "1e-4"], "--fine-tune-lr sets the final surrogate's fine-tune"),
        (["--budget", "1h", "--fine-tune-epochs", "0"], "--fine-tune-epochs sets the final surrogate's fine-tune"),
        (["--fine-tune-epochs", "0"], "give --budget"),
        (["--prior-epochs", "400"], "give --budget"),
        (["--budget", "1h", "--prior-epochs", "400"], "--prior-epochs sets the prior's pre-training"),
        (["--budget", "1h", "--prior-epochs", "0", "--prior-param", "a1=3", "--prior-samples", "10"], "--prior-epochs"),
        (["--budget", "1h", "--fine-tune-lr", "0", "--prior-param", "a1=3", "--prior-samples", "10"], "fine_tune_lr"),
        (["--budget", "1h", "--calibrate-prior"], "--calibrate-prior fits the prior model's rough parameters"),
        (["--rough-prior-samples", "100"], "give --budget"),
        (["--rough-prior-epochs", "50"], "give --budget"),
        (
            ["--budget", "1h", "--prior-param", "a1=3", "--prior-samples", "10", "--rough-prior-samples", "5"],
            "--rough-prior-samples sizes the rough prior that a calibration replaces after round 0: give "
            "--calibrate-prior",
        ),
        (
            ["--budget", "1h", "--prior-param", "a1=3", "--prior-samples", "10", "--rough-prior-epochs", "5"],
            "--rough-prior-epochs sizes the rough prior",
        ),
        (
            [
                "--budget",
                "1h",
                "--calibrate-prior",
                "--prior-param",
                "a1=3",
                "--prior-samples",
                "10",
                "--rough-prior-samples",
                "0",
            ],
            "--rough-prior-samples",
        ),
        # one batch's options: a campaign ignored them (and --samples gave it another key, so another campaign)
        (["--budget", "1h", "--samples", "50"], "--samples and --folder are one batch's"),
        (["--budget", "1h", "--folder", "elsewhere"], "--samples and --folder are one batch's"),
    ],
)
def test_acquire_refuses_a_campaign_it_cannot_run(tmp_path, args, message):
    from typer.testing import CliRunner

    from harmonicff.cli import app

    p = CliRunner().invoke(
        app, ["acquire", "--plant", "friction", "--scale", "quick", *args, "--store", str(tmp_path / "s")]
    )
    assert p.exit_code == 2 and message in p.output and "Traceback" not in p.output, p.output
    assert not list((tmp_path / "s").glob("campaigns/*/round_*/rig.json"))


# a value other than the default for each planning option of acquire (CampaignSettings' fields)
PLANNING_VALUES = {
    "rounds": 3,
    "prior_param": ["a1=3"],
    "prior_samples": 100,
    "prior_epochs": 40,
    "rough_prior_samples": 50,
    "rough_prior_epochs": 20,
    "polish_proposals": True,
    "reference_pool": 4,
    "start_fraction": 0.25,
    "calibrate_prior": True,
    "fine_tune_lr": 1e-4,
    "fine_tune_epochs": 0,
}


def test_acquires_campaign_options_are_refused_without_a_budget_and_planned_with_one():
    """Every field of acquire's campaign group (those of today and any added later) is refused alone
    without --budget, naming --budget, and with --budget the group plans exactly what campaign_plan
    plans from the same values; a falsy value given (--fine-tune-epochs 0) counts as given."""
    import dataclasses

    from harmonicff.cli_campaign import CampaignSettings
    from harmonicff.pipeline.campaign import campaign_plan

    names = [f.name for f in dataclasses.fields(CampaignSettings) if f.name != "budget"]
    assert sorted(names) == sorted(PLANNING_VALUES), "a new campaign option needs a value in PLANNING_VALUES"
    rec, _ = quick("friction")
    assert CampaignSettings().given() == [] and CampaignSettings().plan(rec) is None
    for name in names:
        alone = CampaignSettings(**{name: PLANNING_VALUES[name]})
        assert alone.given() == [f"--{name.replace('_', '-')}"]
        with pytest.raises(UserError, match="plan a campaign: give --budget too"):
            alone.plan(rec)
    values = {"prior_param": ["a1=3"], "prior_samples": 100, "prior_epochs": 40, "fine_tune_epochs": 0}
    values |= {"calibrate_prior": True, "rough_prior_samples": 50, "start_fraction": 0.25, "reference_pool": 4}
    got = CampaignSettings(budget="15min", **values).plan(rec)
    more = {k: values[k] for k in ("prior_epochs", "fine_tune_epochs", "rough_prior_samples", "start_fraction")}
    how = {"calibrate_prior": True, "reference_pool": 4, "polish_proposals": False}
    want = campaign_plan(900.0, None, {"a1": 3.0}, 100, recipe=rec, **how, **more)
    assert got == want and got.budget_s == 900.0 and got.fine_tune_epochs == 0 and got.rough_prior_samples == 50


@pytest.mark.parametrize(
    ("rig", "message"),
    [
        (["--rig", "opcua", "--endpoint", "opc.tcp://127.0.0.1:1"], "nothing was played. Is the server running"),
        (["--rig", "command", "--rig-command", "no_such_rig_player {folder}"], "is not a program on PATH"),
    ],
)
def test_a_rig_that_cannot_be_reached_is_said_before_the_prior_is_computed(tmp_path, rig, message):
    """A campaign whose rig is not there (nothing listening, a mistyped program) fails at once, before the
    prior's signals are simulated and trained on (minutes at the rig scale), with nothing written."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    args = ["acquire", "--plant", "friction", "--scale", "quick", "--budget", "15min", *rig]
    args += ["--prior-samples", "200", "--prior-param", "a1=480", "--store", str(tmp_path / "s")]
    p = CliRunner().invoke(app, args)
    assert p.exit_code == 2 and message in p.output and "Traceback" not in p.output, p.output
    assert not (tmp_path / "s" / "simulate").exists() and not (tmp_path / "s" / "campaigns").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--budget", "1e9h"], "campaign round 0 of 85,500,000,000 signals"),
        (["--budget", "5min", "--prior-param", "a1=480", "--prior-samples", str(10**11)], "lower --prior-samples"),
        (
            ["--budget", "5min", "--prior-param", "a1=480", "--prior-samples", "100", "--calibrate-prior"]
            + ["--rough-prior-samples", str(10**11)],
            "lower --rough-prior-samples",
        ),
    ],
)
def test_a_campaign_too_large_for_the_machine_is_refused_before_writing(tmp_path, args, message):
    """A budget or a prior a thousand times too large: exit 2 with what it needs and what to lower, before any
    folder is made (it was MemoryError in the start's design)."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    st = tmp_path / "s"
    p = CliRunner().invoke(app, ["acquire", "--plant", "friction", "--scale", "quick", *args, "--store", str(st)])
    assert p.exit_code == 2 and message in p.output and "GB of memory" in p.output, p.output
    assert "nothing was written" in p.output and "Traceback" not in p.output, p.output
    assert not list(st.glob("campaigns/*")) and not list(st.glob("simulate/*")), list(st.rglob("*"))


def test_the_play_order_visits_every_signal_once_nearest_first():
    from harmonicff.sequential import neighbour_order

    rec, _ = quick("friction")
    f = start_design(rec, 60, seed=2)
    order = neighbour_order(f)
    assert sorted(order) == list(range(60)) and order[0] == 0
    d = lambda a, b: float(((f[a] - f[b]) ** 2).sum())  # noqa: E731
    for i in range(1, 60):  # each step goes to the nearest signal not yet played
        rest = [j for j in range(60) if j not in set(order[:i])]
        assert d(order[i - 1], order[i]) == min(d(order[i - 1], j) for j in rest)
    tour = sum(d(order[i - 1], order[i]) ** 0.5 for i in range(1, 60))
    assert tour < 0.8 * sum(d(i - 1, i) ** 0.5 for i in range(1, 60))  # shorter than the design's own order


def test_polished_proposals_centre_on_the_input_validate_plays(quick_runs, monkeypatch):
    """--polish-proposals: the candidates sit around G's input polished through F (the input validate
    plays), which J_FF through F scores better than G's own; off, nothing is polished."""
    import torch

    from harmonicff import learning, sequential
    from harmonicff.objective import feature_weights

    st, rec, _ = quick_runs["friction"]
    g = open_zarr(st.latest("spectra", plant="friction"))
    ok = g["usable"][:]
    U, Y = g["U"][:][ok], g["Y"][:][ok]
    models = sequential.train_ensemble(U, Y, rec, 2, 0, None, epochs=10)
    env = learning.training_envelope(U)
    calls = []
    real = sequential.polish

    def recording(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append((args, out))
        return out

    monkeypatch.setattr(sequential, "polish", recording)
    scale = 180 / np.pi
    base = dict(budget_s=100.0, candidates=1, explore_fraction=0.0)
    plain = sequential.propose(models, env, rec, Campaign(**base), 6, 1, scale)
    assert calls == []
    polished = sequential.propose(models, env, rec, Campaign(**base, polish_proposals=True), 6, 1, scale)
    assert len(calls) == 1 and not np.allclose(np.sort(plain.features, 0), np.sort(polished.features, 0))
    (sur, gen, refs, *_), candidates = calls[0]
    u_pol, j_pol, _ = candidates.best()
    w = feature_weights(rec.grid.harmonics, rec.generator.bin_weights).double()
    with torch.no_grad():
        r = torch.as_tensor(refs)
        j_gen = (torch.sum(w * ((r - sur(gen(r))) * scale) ** 2, dim=-1) / r.shape[-1]).numpy()
    assert np.all(j_pol <= j_gen * (1 + 1e-9)) and np.mean(j_pol) < np.mean(j_gen)
    assert np.allclose(np.sort(polished.features, 0), np.sort(sequential.cap_to_excitation(u_pol, rec)[0], 0))


def test_a_reference_pool_plays_the_references_the_ensemble_is_least_sure_of(quick_runs):
    """--reference-pool N: N class references are drawn per targeted signal and those played are drawn in
    proportion to the ensemble's disagreement on G's input, so they are more uncertain than the pool on
    average; the default (1) plays every reference drawn and keeps the campaign's key."""
    from harmonicff import learning, sequential
    from harmonicff.pipeline.campaign import plan_config

    st, rec, _ = quick_runs["friction"]
    g = open_zarr(st.latest("spectra", plant="friction"))
    ok = g["usable"][:]
    U, Y = g["U"][:][ok], g["Y"][:][ok]
    models = sequential.train_ensemble(U, Y, rec, 3, 0, None, epochs=10)
    scale = 180 / np.pi
    pool = U[:400]
    keep = sequential.uncertain_rows(models, pool, 100, scale, [0, 1, 11])
    assert len(set(keep.tolist())) == 100 and keep.max() < len(pool)
    score = sequential.predictions(models, pool).var(axis=0).sum(axis=1)
    # a uniform draw would give the pool's mean and a quarter from its most uncertain quarter
    top = score >= np.quantile(score, 0.75)
    assert score[keep].mean() > 1.15 * score.mean() and top[keep].mean() > 0.32
    # the same seed draws the same rows; another seed other ones
    assert np.array_equal(keep, sequential.uncertain_rows(models, pool, 100, scale, [0, 1, 11]))
    assert not np.array_equal(keep, sequential.uncertain_rows(models, pool, 100, scale, [0, 2, 11]))
    env = learning.training_envelope(U)
    base = dict(budget_s=100.0, candidates=1, explore_fraction=0.0)
    one = sequential.propose(models, env, rec, Campaign(**base), 6, 1, scale)
    four = sequential.propose(models, env, rec, Campaign(**base, reference_pool=4), 6, 1, scale)
    assert one.targeted == four.targeted == 6 and not np.allclose(np.sort(one.features, 0), np.sort(four.features, 0))
    assert "reference_pool" not in plan_config(Campaign(budget_s=100.0))
    assert plan_config(Campaign(budget_s=100.0, reference_pool=4))["reference_pool"] == 4


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_arcsine_references_crowd_the_class_edges_and_keep_its_bounds_and_phases(kind, quick_runs):
    """reference_density = "arcsine": the same class and hypercube, each amplitude coordinate through the
    arcsine quantile, so its share at the top tenth of its range is P(x > 0.9) = 2 asin(sqrt(0.1)) / pi
    (0.205; a uniform draw gives 0.1); phases and bounds unchanged; the default keeps every key."""
    from harmonicff import learning, sequential
    from harmonicff.pipeline.campaign import plan_config
    from harmonicff.references import reference_class_features

    rec, _ = load_recipe(kind, "rig")
    rc = rec.generator.references
    g, k1 = rec.grid, rc.fundamental
    uniform, edges = (reference_class_features(g, rc, 6000, seed=5, density=d) for d in ("uniform", "arcsine"))
    top = 2 * np.arcsin(np.sqrt(0.1)) / np.pi
    for feats in (uniform, edges):
        a1 = np.hypot(feats[:, 2 * k1 - 1], feats[:, 2 * k1])
        assert a1.min() >= rc.amplitude[0] - 1e-12 and a1.max() <= rc.amplitude[1] + 1e-12
    share = [np.mean((np.hypot(f[:, 2 * k1 - 1], f[:, 2 * k1]) - rc.amplitude[0]) / np.ptp(rc.amplitude) > 0.9)
             for f in (uniform, edges)]  # fmt: skip
    assert share[0] == pytest.approx(0.1, abs=0.01) and share[1] == pytest.approx(top, abs=0.01)
    # an extra harmonic's amplitude as a share of its bound decay A1 k1 / k: the same law where it is drawn
    extras = [h for h in rc.extra_harmonics if h != 0]  # the friction class has none
    for feats, want in ((uniform, 0.1), (edges, top)) if extras else ():
        k = extras[0]
        a1, ak = np.hypot(feats[:, 2 * k1 - 1], feats[:, 2 * k1]), np.hypot(feats[:, 2 * k - 1], feats[:, 2 * k])
        x = ak[ak > 0] / (rc.extra_decay * a1[ak > 0] * k1 / k)
        assert x.max() <= 1 + 1e-12 and np.mean(x > 0.9) == pytest.approx(want, abs=0.02)
    # phases: uniform either way (the fundamental's, over the whole circle)
    phase = np.arctan2(edges[:, 2 * k1 - 1], -edges[:, 2 * k1]) % (2 * np.pi)
    assert np.histogram(phase, bins=8, range=(0, 2 * np.pi))[0].min() > 0.9 * len(phase) / 8
    with pytest.raises(ValueError, match="density"):
        reference_class_features(g, rc, 10, density="edges")
    assert "reference_density" not in plan_config(Campaign(budget_s=100.0))
    assert plan_config(Campaign(budget_s=100.0, reference_density="arcsine"))["reference_density"] == "arcsine"
    # a round's targeted proposals take it: other references, so other inputs
    st, qrec, _ = quick_runs[kind]
    data = open_zarr(st.latest("spectra", plant=kind))
    ok = data["usable"][:]
    U, Y = data["U"][:][ok], data["Y"][:][ok]
    models = sequential.train_ensemble(U, Y, qrec, 2, 0, None, epochs=5)
    env, scale = learning.training_envelope(U), float(data.attrs["display_scale"])
    base = dict(budget_s=100.0, candidates=1, explore_fraction=0.0)
    one = sequential.propose(models, env, qrec, Campaign(**base), 6, 1, scale)
    arc = sequential.propose(models, env, qrec, Campaign(**base, reference_density="arcsine"), 6, 1, scale)
    assert one.targeted == arc.targeted == 6 and not np.allclose(np.sort(one.features, 0), np.sort(arc.features, 0))


@pytest.mark.parametrize(
    ("plant", "args", "expected"),
    [
        ("friction", [], 0.3),
        ("friction", ["--start-fraction", "0.55"], 0.55),
        ("eha", [], 0.5),
        ("eha", ["--start-fraction", "0.3"], 0.3),
    ],
)
def test_acquire_plans_the_space_filling_start_it_is_given(tmp_path, monkeypatch, plant, args, expected):
    """--start-fraction reaches the campaign's plan (and so its folder and keys); without it, the recipe's
    [campaign] table (the EHA's: 0.5), else the schema's default."""
    from typer.testing import CliRunner

    import harmonicff.pipeline.campaign as campaign
    from harmonicff.cli import app

    planned = []

    def capture(recipe, store, adapter, plan, **kw):
        planned.append(plan)
        raise UserError("captured")

    monkeypatch.setattr(campaign, "run_campaign", capture)
    cmd = ["acquire", "--plant", plant, "--scale", "quick", "--budget", "1h", *args, "--store", str(tmp_path)]
    p = CliRunner().invoke(app, cmd)
    assert p.exit_code == 2 and "captured" in p.output, p.output
    assert [pl.start_fraction for pl in planned] == [expected]


@pytest.mark.parametrize("kind", ["friction", "eha"])
def test_a_recipes_campaign_table_is_in_no_key(kind):
    """The [campaign] table only plans: the recipe's dump, which every stage key records, is the same
    with or without it, and a campaign's folder changes exactly when the plan it gives changes."""
    rec, _ = load_recipe(kind, "quick")
    bare = rec.model_copy(update={"campaign": {}})
    assert canonical_json(rec.model_dump(mode="json")) == canonical_json(bare.model_dump(mode="json"))
    assert "campaign" not in rec.model_dump() and Recipe.model_validate(rec.model_dump()).campaign == {}
    store = Store(Path("/nonexistent-store"))
    from_table, bare_plan = campaign_plan(600.0, recipe=rec), campaign_plan(600.0, recipe=bare)
    assert bare_plan == Campaign(budget_s=600.0)
    same_plan = from_table == bare_plan
    assert same_plan == (kind == "friction")  # the EHA's table moves its start to 0.5
    rig = virtual_adapter(snr_db=30.0)
    folders = [campaign_folder(store, r, p, 1000.0, rig) for r, p in [(rec, from_table), (bare, bare_plan)]]
    assert (folders[0] == folders[1]) == same_plan
    # and exactly when the rig changes: the virtual rig at another --snr is another rig
    assert campaign_folder(store, rec, from_table, 1000.0, virtual_adapter(snr_db=30.0)) == folders[0]
    assert campaign_folder(store, rec, from_table, 1000.0, virtual_adapter(snr_db=20.0)) != folders[0]
    # a flag beats the table
    assert campaign_plan(600.0, recipe=rec, start_fraction=0.3) == bare_plan


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("start_fraction = 1.5", "campaign: start_fraction: Input should be less than or equal to 1"),
        ("start_fractoin = 0.5", "campaign: start_fractoin: Extra inputs are not permitted"),
        ("budget_s = 3600", "budget_s belong to one campaign"),
        ("prior_samples = 10", "prior_samples belong to one campaign"),
        ('rounds = "five"', "campaign: rounds: Input should be"),
        ("fine_tune_lr = 0", "campaign: fine_tune_lr: Input should be greater than 0"),
        ("fine_tune_epochs = -1", "campaign: fine_tune_epochs: Input should be greater than or equal to 0"),
        ('calibrate_prior = "perhaps"', "campaign: calibrate_prior: Input should be a valid boolean"),
    ],
)
def test_a_campaign_table_the_schema_refuses_is_exit_2_naming_the_file(tmp_path, table, message):
    from typer.testing import CliRunner

    from harmonicff.cli import app

    path = tmp_path / "r.toml"
    path.write_text((REPO / "stages" / "friction.toml").read_text() + f"\n[campaign]\n{table}\n")
    store = tmp_path / "store"
    cmd = ["acquire", "--plant-spec", str(path), "--scale", "quick", "--budget", "1h", "--store", str(store)]
    p = CliRunner().invoke(app, cmd)
    out = " ".join(p.output.split())
    assert p.exit_code == 2 and str(path.name) in out and message in out, out
    assert not store.exists() or not list(store.rglob("manifest.json"))


def test_a_campaign_keeps_the_torch_thread_count_it_started_with(tmp_path):
    """pinned_threads (the campaign's folder, fit-surrogate's temporary folder): the first call records
    torch's count in the folder and trains with it; a later one (a resumed campaign) trains with the
    recorded count whatever its process has, and gives the process its own back after. A threads.json
    edited into something else is an integrity error."""
    from harmonicff.pipeline.lifecycle import THREADS_JSON, pinned_threads

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with pinned_threads(tmp_path) as n:
            assert n == 2 == torch.get_num_threads()
        assert json.loads((tmp_path / THREADS_JSON).read_text()) == {"torch_threads": 2}
        torch.set_num_threads(1)
        with pinned_threads(tmp_path) as n:
            assert n == 2 == torch.get_num_threads()
        assert torch.get_num_threads() == 1
        bads = ("0", "true", '"2"', "2.0", "5000")
        for bad in [*(f'{{"torch_threads": {b}}}' for b in bads), "{}", "[2]", "{"]:
            (tmp_path / THREADS_JSON).write_text(bad)
            with pytest.raises((IntegrityError, UserError), match=THREADS_JSON):
                with pinned_threads(tmp_path):
                    pass
            assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_campaign_whose_surrogates_cannot_fit_in_memory_is_refused_before_the_rig_plays(tmp_path):
    """Its rounds' ensembles train on everything recorded: a surrogate of hidden = [1e8] was an OS kill at
    round 1, after round 0 had been played on the rig. Exit 2 before anything is exported or played."""
    from typer.testing import CliRunner

    from harmonicff.cli import app

    from .conftest import REPO

    text = (REPO / "stages" / "friction.toml").read_text()
    assert "surrogate = { hidden = [64, 64]," in text
    spec = tmp_path / "huge.toml"
    spec.write_text(text.replace("surrogate = { hidden = [64, 64],", "surrogate = { hidden = [100000000],"))
    args = ["acquire", "--plant-spec", str(spec), "--scale", "quick", "--budget", "15min"]
    p = CliRunner().invoke(app, [*args, "--store", str(tmp_path / "s")])
    assert p.exit_code == 2 and "training the campaign's surrogates" in p.output, p.output
    assert not list((tmp_path / "s").rglob("excitation.json")) and not list((tmp_path / "s").rglob("rig.json"))


@pytest.mark.parametrize("n", [1, 12, 64, 65, 97, 400])
def test_the_calibration_fits_on_at_most_its_share_of_round_0_spread_over_it(n):
    from harmonicff.pipeline.campaign import CALIBRATION_SIGNALS, calibration_rows

    rows = calibration_rows(n)
    assert len(rows) == min(n, CALIBRATION_SIGNALS) and len(set(rows.tolist())) == len(rows)
    assert rows[0] == 0 and rows[-1] == n - 1 and np.all(np.diff(rows) > 0)
    if n > CALIBRATION_SIGNALS:  # evenly: no gap more than one step wider than the mean
        assert np.diff(rows).max() <= np.ceil((n - 1) / (CALIBRATION_SIGNALS - 1))


def test_no_epochs_keeps_a_prior_and_is_refused_where_there_is_nothing_to_keep():
    """epochs = 0 is a fine-tune that keeps its start (the prior's weights, bit for bit); a fresh surrogate
    or a generator with no epochs would be untrained, and is refused saying so."""
    from harmonicff.learning import TrainingRun, train_surrogate
    from harmonicff.progress import SilentProgress
    from harmonicff.schemas import Generator

    rec, _ = quick("friction")
    rng = np.random.default_rng(0)
    U = rng.normal(size=(40, rec.grid.n_features))
    Y = 0.5 * U + 0.1 * U**2
    tr, va = np.arange(30), np.arange(30, 40)
    start, _ = train_surrogate(
        U, Y, tr, va, rec.surrogate.model_copy(update={"epochs": 3}), TrainingRun(SilentProgress())
    )
    none = rec.surrogate.model_copy(update={"epochs": 0})
    kept, res = train_surrogate(U, Y, tr, va, none, TrainingRun(SilentProgress(), init_state=start.state_dict()))
    assert res.epochs_run == 0 and res.history == []
    assert all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), kept.state_dict().values(), strict=True))
    with pytest.raises(UserError, match="epochs = 0 trains nothing"):
        train_surrogate(U, Y, tr, va, none, TrainingRun(SilentProgress()))
    raw = rec.generator.model_dump(mode="json")
    raw["network"]["epochs"] = 0
    with pytest.raises(ValueError, match="G has no prior to keep"):
        Generator(**raw)


def test_the_fine_tune_rate_and_a_calibration_without_a_prior_name_no_campaign_differently():
    """fine_tune_lr is the final surrogate's (its key has it), so the campaign's folder and data key do not;
    calibrate_prior with no prior (a recipe's [campaign] table) changes nothing, so it names nothing."""
    from harmonicff.pipeline.campaign import plan_config

    base = campaign_plan(100.0, prior_params={"a1": 1.0}, prior_samples=10)
    assert plan_config(base.model_copy(update={"fine_tune_lr": 1e-4})) == plan_config(base)
    assert plan_config(base.model_copy(update={"fine_tune_epochs": 0})) == plan_config(base)
    assert plan_config(base.model_copy(update={"calibrate_prior": True})) != plan_config(base)
    plain = campaign_plan(100.0)
    assert plan_config(plain.model_copy(update={"calibrate_prior": True})) == plan_config(plain)
    assert "calibrate_prior" not in plan_config(base) and "fine_tune_lr" not in plan_config(base)


def test_a_calibration_is_said_as_factors_of_the_rough_values_and_its_misfit():
    from harmonicff.terminal import calibration_line

    line = calibration_line({**GOOD_CALIBRATION, "at_bound": ["a2"]}, "deg")
    assert line == (
        "a1 x0.833, a2 x1.25 of the rough values; misfit 0.5 -> 0.05 deg rms on 12 of round 0's recordings; "
        "at its bound: a2"
    )
    line = calibration_line({**GOOD_CALIBRATION, "rms_noise": 0.0481}, "deg")
    assert line.endswith("on 12 of round 0's recordings (their noise alone 0.0481)")


GOOD_CALIBRATION = {
    "params": {"a1": 1.0, "a2": 2.5},
    "start": {"a1": 1.2, "a2": 2.0},
    "rms_start": 0.5,
    "rms_fitted": 0.05,
    "signals": 12,
    "evaluations": 20,
    "seconds": 3.0,
    "at_bound": [],
}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["params"].pop("a2"), "params must name the prior's parameters"),
        (lambda d: d["params"].update(a3=1.0), "params must name the prior's parameters"),
        (lambda d: d["params"].update(a1=-1.0), "params['a1'] is -1.0, not a number > 0"),
        (lambda d: d["params"].update(a1=float("nan")), "not a number > 0"),
        (lambda d: d["params"].update(a1=True), "not a number > 0"),
        (lambda d: d["params"].update(a1="1.0"), "not a number > 0"),
        (lambda d: d["params"].update(a1=1.2 * 2.5), "outside the fit's bounds"),
        (lambda d: d.update(params=[1, 2]), "params must name"),
        (lambda d: d["start"].update(a1=1.3), "not from this campaign's prior"),
        (lambda d: d.update(signals=13), "round 0 gives it 12"),
        (lambda d: d.update(signals="12"), "round 0 gives it 12"),
        (lambda d: d.update(rms_fitted=float("inf")), "rms_fitted is inf"),
        (lambda d: d.pop("evaluations"), "evaluations is None"),
        (lambda d: d.update(at_bound=["nope"]), "at_bound must list"),
        (lambda d: d.update(at_bound="a1"), "at_bound must list"),
        (lambda d: d.update(at_bound=[["a1"]]), "at_bound must list"),  # unhashable: no TypeError
        (lambda d: d["params"].update(a1=10**400), "not a number > 0"),  # beyond a float: no OverflowError
        (lambda d: d.update(seconds=10**400), "seconds is"),
    ],
)
def test_a_calibration_json_that_is_not_this_campaigns_fit_is_refused_naming_it(tmp_path, edit, message):
    """What a resumed campaign reads back instead of fitting again builds the prior every later round
    and the final surrogate start from: anything but this plan's fit on round 0's recordings is refused."""
    from harmonicff.pipeline.campaign import _calibration_of

    plan = campaign_plan(100.0, prior_params={"a1": 1.2, "a2": 2.0}, prior_samples=10, calibrate_prior=True)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(GOOD_CALIBRATION))
    assert _calibration_of(path, plan, 12) == GOOD_CALIBRATION  # the untouched one is read as written
    raw = json.loads(json.dumps(GOOD_CALIBRATION))
    edit(raw)
    path.write_text(json.dumps(raw))
    with pytest.raises(IntegrityError, match="remove the file and rerun") as exc:
        _calibration_of(path, plan, 12)
    assert message in str(exc.value) and str(path) in str(exc.value)


@pytest.mark.parametrize("body", [b"[1, 2]", b"\xff\xfe", b'{"params": ', b"x" * (2**21)])
def test_a_calibration_json_that_is_not_a_json_object_is_exit_2_material(tmp_path, body):
    from harmonicff.pipeline.campaign import _calibration_of

    plan = campaign_plan(100.0, prior_params={"a1": 1.2, "a2": 2.0}, prior_samples=10, calibrate_prior=True)
    path = tmp_path / "calibration.json"
    path.write_bytes(body)
    with pytest.raises(UserError, match=str(path).replace(".", r"\.")):
        _calibration_of(path, plan, 12)


@pytest.mark.parametrize("value", ["low", True, -1.0, float("nan"), 10**400, [1], {"a": 1}, 2.5])
def test_a_round_record_number_that_is_not_one_is_an_integrity_error_naming_it(tmp_path, value):
    """round.json / proposal.json read back by a resumed campaign: anything but a number >= 0 (an integer
    where a count is asked) is an integrity error naming the file, never a crash (10**400 is beyond a float)."""
    from harmonicff.pipeline.campaign import _numbers_of

    path = tmp_path / "round.json"
    path.write_text(json.dumps({"targeted": value, "capped": 3}))
    assert _numbers_of(path, ("capped",), int) == {"capped": 3}
    with pytest.raises(IntegrityError, match=r"round\.json: targeted is .*remove the file and rerun"):
        _numbers_of(path, ("targeted", "capped"), int)


@pytest.mark.parametrize(("given", "expected"), [([], 200), (["--prior-epochs", "400"], 400)])
def test_acquire_passes_prior_epochs_to_the_campaign_it_plans(tmp_path, monkeypatch, given, expected):
    """--prior-epochs sets Campaign.prior_epochs (what the prior's pre-training runs); without it the
    recipe's [campaign] table, else the schema's 200."""
    from typer.testing import CliRunner

    import harmonicff.pipeline.campaign as campaign
    from harmonicff.cli import app

    planned = []
    monkeypatch.setattr(campaign, "run_campaign", lambda rec, store, adapter, plan, **kw: planned.append(plan))
    monkeypatch.setattr("harmonicff.cli.campaign_lines", lambda res: None)
    args = ["--budget", "1h", "--prior-param", "a1=3", "--prior-samples", "10", *given]
    p = CliRunner().invoke(app, ["acquire", "--plant", "friction", "--scale", "quick", *args, "--store", str(tmp_path)])
    assert p.exit_code == 0, p.output
    assert [x.prior_epochs for x in planned] == [expected]


@pytest.mark.parametrize(
    ("given", "expected"),
    [([], (None, None)), (["--rough-prior-samples", "300", "--rough-prior-epochs", "20"], (300, 20))],
)
def test_acquire_passes_the_rough_priors_size_to_the_campaign_it_plans(tmp_path, monkeypatch, given, expected):
    """--rough-prior-samples, --rough-prior-epochs set Campaign.rough_prior_samples, rough_prior_epochs of a
    calibrated campaign (None: the prior's own), and the plan's rough prior is that size."""
    from typer.testing import CliRunner

    import harmonicff.pipeline.campaign as campaign
    from harmonicff.cli import app

    planned = []
    monkeypatch.setattr(campaign, "run_campaign", lambda rec, store, adapter, plan, **kw: planned.append(plan))
    monkeypatch.setattr("harmonicff.cli.campaign_lines", lambda res: None)
    args = ["--budget", "1h", "--prior-param", "a1=3", "--prior-samples", "1000", "--calibrate-prior", *given]
    p = CliRunner().invoke(app, ["acquire", "--plant", "friction", "--scale", "quick", *args, "--store", str(tmp_path)])
    assert p.exit_code == 0, p.output
    assert [(x.rough_prior_samples, x.rough_prior_epochs) for x in planned] == [expected]
    rough = campaign.rough_prior_plan(planned[0])
    assert (rough.prior_samples, rough.prior_epochs) == (expected[0] or 1000, expected[1] or 200)
