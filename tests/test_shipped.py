"""Shipped checkpoints (shipped.py): weights only, loadable as finished runs, installed byte for
byte into a reference-mode run folder, inside the reference folder's 40 MB budget."""
import json

import numpy as np
import pytest
import torch

from romanflow_lite import series, shipped, trainer
from romanflow_lite.base.files import load_checkpoint, save_checkpoint, sha256_file
from romanflow_lite.il import NLLLearner
from romanflow_lite.run_folder import RunFolder, check_reference, reference_sample
from romanflow_lite.tools.report import reference as ref

from test_train import CFG, fit, make_policy, toy_data

pytestmark = pytest.mark.usefixtures("one_thread")


def trained(tmp_path, kind="flow", name="il.pt", inputs=None):
    train, val = toy_data()
    model = make_policy(kind)
    history = fit(model, train, val, CFG, tmp_path / name, inputs=inputs or {"dataset": "d" * 64})
    return model, history, tmp_path / name


def same_weights(a, b):
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_a_weights_only_checkpoint_is_a_finished_run(tmp_path):
    model, history, path = trained(tmp_path)
    state = load_checkpoint(path)
    light = shipped.weights_only(state, series.IL_FLOW)
    assert not set(NLLLearner.optimizer_keys) & set(light) and light["weights_only"] is True
    save_checkpoint(light, tmp_path / "shipped.pt")
    assert (tmp_path / "shipped.pt").stat().st_size < 0.6 * path.stat().st_size  # Adam's moments gone
    # trainer.fit finds it finished: nothing trained, the history and the weights are the run's
    train, val = toy_data()
    fresh = make_policy()
    torch.nn.init.zeros_(next(fresh.parameters()))
    again = fit(fresh, train, val, CFG, tmp_path / "shipped.pt", inputs={"dataset": "d" * 64})
    assert again == history and same_weights(fresh, model)
    # stopped half way, it cannot be resumed without its optimiser state
    save_checkpoint({**light, "step": 4}, tmp_path / "half.pt")
    with pytest.raises(ValueError, match=r"half.pt: a weights-only checkpoint .* step 4 of 12 cannot be resumed"):
        fit(make_policy(), train, val, CFG, tmp_path / "half.pt")


def test_ship_points_inputs_at_the_shipped_copies(tmp_path, monkeypatch):
    run = tmp_path / "run" / "checkpoints"
    run.mkdir(parents=True)
    _, _, flow = trained(run, "flow", series.checkpoint_name(series.IL_FLOW, "metaworld", 0))
    # an artificial chain: "BC" trained from the flow file, as NF-IQL is from IL
    _, _, bc = trained(run, "bc", series.checkpoint_name(series.IL_BC, "metaworld", 0),
                       inputs={"dataset": "d" * 64, "il_flow": sha256_file(flow)})
    monkeypatch.setitem(shipped.SHIPPED, "metaworld", (series.IL_FLOW, series.IL_BC))
    written = shipped.ship(run, tmp_path / "out", ["metaworld", "robosuite/can"])  # can ships nothing
    assert sorted(written) == sorted([flow.name, bc.name])
    packed = {f: load_checkpoint(tmp_path / "out" / f) for f in written}
    copy = shipped.unpack(packed[bc.name])
    # the BC copy records the sha256 of the flow file as install will write it
    assert copy["inputs"] == {"dataset": "d" * 64, "il_flow": packed[flow.name]["installed_sha256"]}
    assert written[flow.name] == sha256_file(tmp_path / "out" / flow.name)
    # a file whose upstream is not shipped ahead of it is refused, naming the input
    monkeypatch.setitem(shipped.SHIPPED, "metaworld", (series.IL_BC,))
    with pytest.raises(ValueError, match=r"trained from \['il_flow'\]"):
        shipped.ship(run, tmp_path / "out2", ["metaworld"])
    monkeypatch.setitem(shipped.SHIPPED, "metaworld", (series.IL_FLOW, series.NFIQL))
    with pytest.raises(FileNotFoundError, match="03_nfiql_metaworld_s0.pt: a shipped checkpoint is missing"):
        shipped.ship(run, tmp_path / "out3", ["metaworld"])


STATE = {"model": {"w": torch.arange(6.0).reshape(2, 3)}, "step": 12, "weights_only": True,
         "inputs": {"dataset": "d" * 64}}


def fake_reference(tmp_path, files=("02_il_flow_metaworld_s0.pt",)):
    """A reference part shipping packed checkpoints of STATE."""
    part = tmp_path / "ref" / "smoke" / "metaworld"
    (part / "checkpoints").mkdir(parents=True)
    packed = shipped.pack(STATE)
    for file in files:
        save_checkpoint({**packed, "installed_sha256": shipped._installed_sha256(shipped.unpack(packed))},
                        part / "checkpoints" / file)
    (part / "provenance.json").write_text(json.dumps(
        {"files": {f"checkpoints/{f}": sha256_file(part / "checkpoints" / f) for f in files}}))
    return tmp_path / "ref", part


def installed_state(path):
    state = load_checkpoint(path)
    return torch.equal(state["model"]["w"], STATE["model"]["w"]) and state["step"] == 12


def test_pack_is_lossless_and_smaller_on_float_weights():
    g = torch.Generator().manual_seed(0)
    state = {"model": {"w": 0.02 * torch.randn(256, 256, generator=g), "b": torch.zeros(256),
                       "h": torch.randn(8, generator=g).to(torch.bfloat16), "i": torch.arange(5)},
             "history": {"loss": [1.0, 0.5]}, "pair": (1, "a"), "step": 3}
    back = shipped.unpack(shipped.pack(state))
    for k, t in state["model"].items():
        assert back["model"][k].dtype == t.dtype and torch.equal(back["model"][k], t), k
    assert back["history"] == state["history"] and back["pair"] == (1, "a") and back["step"] == 3
    raw = shipped._installed_sha256(state)
    assert raw == shipped._installed_sha256(back)  # the same file bytes after the round trip
    import io
    a, b = io.BytesIO(), io.BytesIO()
    torch.save(state, a)
    torch.save(shipped.pack(state), b)
    assert len(b.getvalue()) < 0.95 * len(a.getvalue())


def test_install_copies_the_recorded_file_once(tmp_path):
    root, part = fake_reference(tmp_path)
    target = tmp_path / "run" / "checkpoints" / "02_il_flow_metaworld_s0.pt"
    assert shipped.install("smoke", target.name, target, root) is True
    assert installed_state(target)
    assert sha256_file(target) == load_checkpoint(root / "smoke" / "metaworld" / "checkpoints" / target.name)[
        "installed_sha256"]
    assert shipped.install("smoke", target.name, target, root) is False  # the run's own file stays
    assert shipped.install("smoke", "03_nfiql_metaworld_s0.pt", tmp_path / "x.pt", root) is False
    save_checkpoint({"edited": True}, part / "checkpoints" / target.name)
    with pytest.raises(ValueError, match="damaged or was replaced"):
        shipped.install("smoke", target.name, tmp_path / "other.pt", root)


def test_reference_mode_of_a_run_folder(tmp_path, monkeypatch):
    root, _ = fake_reference(tmp_path)
    monkeypatch.setattr(shipped, "REFERENCE_ROOT", root)
    monkeypatch.setattr(RunFolder, "dataset_id", lambda self, name: "d" * 64)  # the reference's data
    folder = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", reference=True)
    assert folder.names == [n for n in folder.names if n in shipped.SHIPPED] and folder.seeds("metaworld") == [0]
    assert not folder.options.baselines and folder.options.ablation_benchmarks == ()
    path = folder.upstream(series.IL_FLOW, "metaworld", 0)  # installed on the way
    assert installed_state(path) and folder.installed == [path.name]
    # "upstream": another notebook's model is installed, this stage's own is trained
    own = RunFolder("02", "smoke", 0, tmp_path / "run2", tmp_path / "data", reference="upstream")
    assert not own.checkpoint(series.IL_FLOW, "metaworld", 0).exists()
    plain = RunFolder("03", "smoke", 0, tmp_path / "run3", tmp_path / "data")
    monkeypatch.setattr(shipped, "REFERENCE_ROOT", tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="the smoke reference ships no checkpoints"):
        RunFolder("03", "smoke", 0, tmp_path / "run4", tmp_path / "data", reference=True)
    assert not plain.checkpoint(series.IL_FLOW, "metaworld", 0).exists()
    # a shipped model that the reference lists but this reference lacks is an error, not an hour of training
    with pytest.raises(FileNotFoundError, match="02_il_bc_metaworld_s0.pt: reference mode, but the smoke "
                                                "reference does not ship it"):
        folder.upstream(series.IL_BC, "metaworld", 0)
    # a run folder holds one mode
    with pytest.raises(ValueError, match="a run folder of REFERENCE = True, asked for REFERENCE = False"):
        RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data")
    with pytest.raises(ValueError, match="made with SEED 0"):
        RunFolder("03", "smoke", 1, tmp_path / "run5", tmp_path / "data", reference=True)
    with pytest.raises(ValueError, match="REFERENCE must be one of"):
        check_reference("yes")
    with pytest.raises(ValueError, match="REFERENCE must be one of"):
        check_reference(1)
    assert [reference_sample(n) for n in (1, 9, 20, 50)] == [1, 1, 2, 5]


def test_a_shipped_model_of_other_data_is_refused_and_removed(tmp_path, monkeypatch):
    root, _ = fake_reference(tmp_path)
    monkeypatch.setattr(shipped, "REFERENCE_ROOT", root)
    monkeypatch.setattr(RunFolder, "dataset_id", lambda self, name: "e" * 64)  # notebook 00 made other bytes
    monkeypatch.setattr(RunFolder, "dataset_path", lambda self, name: tmp_path / "data" / "mt50.hdf5")
    folder = RunFolder("03", "smoke", 0, tmp_path / "run", tmp_path / "data", reference=True)
    with pytest.raises(ValueError, match=r"dataset sha256 dddddddddddd\.\.\., but .*mt50.hdf5 is eeeeeeeeeeee"):
        folder.upstream(series.IL_FLOW, "metaworld", 0)
    assert not folder.checkpoint(series.IL_FLOW, "metaworld", 0, tag="_x").exists()
    assert not (tmp_path / "run" / "checkpoints" / "02_il_flow_metaworld_s0.pt").exists()


def test_each_stems_learner_state_that_only_resuming_needs():
    from romanflow_lite import distill, il, offline_rl
    assert shipped.optimizer_keys(series.IL_FLOW) == shipped.optimizer_keys(series.FILTERED_BC) == il.NLLLearner.optimizer_keys
    for stem in (series.NFIQL, series.NFIQL_HUBL, series.CONTROL):  # the control is an NFIQL run at beta 0
        assert shipped.optimizer_keys(stem) == offline_rl.NFIQL.optimizer_keys == ("q_opt", "v_opt", "a_opt")
    assert shipped.optimizer_keys(series.STUDENT) == distill.Distiller.optimizer_keys
    with pytest.raises(ValueError, match="no learner writes checkpoints named '01_toy_flow'"):
        shipped.optimizer_keys(series.TOY_FLOW)


def test_shipped_nfiql_and_student_keep_only_what_deployment_reads(tmp_path):
    """The online critics and the online student are left out; read back, the target critics and
    the EMA take their places, and both files load as finished runs."""
    import test_distill as td
    import test_nfiql as tn
    from romanflow_lite import distill, offline_rl

    data, critics, value, actors = tn.build()
    tn.fit(critics, value, actors, data, tn.CFG, tmp_path / "q.pt", progress=False)
    full = load_checkpoint(tmp_path / "q.pt")
    assert not all(torch.equal(a, b) for a, b in zip(full["critics"].values(), full["target"].values()))
    save_checkpoint(shipped.weights_only(full, series.NFIQL), tmp_path / "q_ship.pt")
    assert (tmp_path / "q_ship.pt").stat().st_size < 0.7 * (tmp_path / "q.pt").stat().st_size
    raw = torch.load(tmp_path / "q_ship.pt", weights_only=True)
    assert "critics" not in raw and raw["stand_ins"] == {"critics": "target"}
    data, critics2, value2, actors2 = tn.build(seed=1)
    target = offline_rl.load_nfiql(tmp_path / "q_ship.pt", critics2, value2, {n: a.model for n, a in actors2.items()})
    for net, key in ((critics2, "target"), (target, "target"), (value2, "value")):
        assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), full[key].values())), key
    again = tn.fit(critics2, value2, actors2, data, tn.CFG, tmp_path / "q_ship.pt", progress=False)
    assert again.keys() == full["history"].keys()
    for k, v in again.items():  # the warm-up rows hold NaN for the actor's terms
        np.testing.assert_array_equal(np.asarray(v), np.asarray(full["history"][k]), err_msg=k)

    d = td.make_distiller()
    trainer.fit(d, td.Batches(), tmp_path / "s.pt", progress=False)
    save_checkpoint(shipped.weights_only(load_checkpoint(tmp_path / "s.pt"), series.STUDENT), tmp_path / "s_ship.pt")
    assert "student" not in torch.load(tmp_path / "s_ship.pt", weights_only=True)
    online = distill.load_student(tmp_path / "s_ship.pt", d.teacher, td.CFG, weights="student")
    assert all(torch.equal(p, q) for p, q in zip(online.student.parameters(), d.ema.parameters()))
    # a file whose stand-in is missing is refused by name
    save_checkpoint({**raw, "stand_ins": {"critics": "nowhere"}}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"bad.pt: reads 'critics' from 'nowhere'"):
        load_checkpoint(tmp_path / "bad.pt")


def test_pack_keeps_empty_and_odd_tensors():
    state = {"e": torch.zeros(0, 3), "s": torch.tensor(2.5), "b": torch.tensor([True, False]),
             "h": torch.arange(4, dtype=torch.float16), "t": torch.arange(6.0).reshape(2, 3).T}
    back = shipped.unpack(shipped.pack(state))
    for k, t in state.items():
        assert back[k].dtype == t.dtype and back[k].shape == t.shape and torch.equal(back[k], t), k


@pytest.mark.parametrize("scale", ref.reference_scales())
def test_the_committed_reference_fits_its_budget(scale):
    size = shipped.folder_bytes(ref.reference_dir(scale))
    print(f"data/reference/{scale}: {size / 1e6:.2f} MB of {shipped.BUDGET_BYTES / 1e6:.0f} MB")
    assert size <= shipped.BUDGET_BYTES, (
        f"data/reference/{scale} holds {size / 1e6:.1f} MB, over the {shipped.BUDGET_BYTES / 1e6:.0f} MB "
        "budget: ship fewer or smaller checkpoints (shipped.SHIPPED)")
