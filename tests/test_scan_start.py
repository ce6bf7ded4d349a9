"""The learned scan start: its correspondences, its place in the fitter (and the fallback when
it is wrong), its training (resumable, able to overfit) and the shipped checkpoint."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import pytest
import torch

from humanfield.models.scan_start import OUTLIER, ScanStartConfig, ScanStartNet, ScanStartOutput, correspondences

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ScanStartConfig(grid=16, point_features=8, channels=(8, 16, 32), head=32)


class _Given(torch.nn.Module):
    """A stand-in network that answers fixed per-point predictions (for every up axis)."""

    def __init__(self, logits: torch.Tensor, code: torch.Tensor) -> None:
        super().__init__()
        self.logits, self.code = logits, code

    def forward(self, x: torch.Tensor) -> ScanStartOutput:
        b = x.shape[0]
        return ScanStartOutput(self.logits[None].expand(b, -1, -1), self.code[None].expand(b, -1, -1))


def _one_hot(part: torch.Tensor) -> torch.Tensor:
    logits = torch.full((part.shape[0], OUTLIER + 1), -10.0)
    logits[torch.arange(part.shape[0]), part] = 10.0
    return logits


def _given_for(model, scan, obs, config, wrong: bool = False) -> _Given:
    """The true parts and codes of the points the fitter's learned start will look at (the same
    seeded subset), or (``wrong``) every point called the top of the head."""
    g = torch.Generator().manual_seed(config.seed)
    m = obs.points.shape[0]
    idx = torch.randperm(m, generator=g)[:2048] if m >= 2048 else torch.randint(m, (2048,), generator=g)
    body = scan.to_scan.inverse().apply(obs.points.double()[idx]).float()
    vid = torch.cdist(body, scan.vertices.float()).argmin(1)
    part, code = model.part[vid], model.semantics[vid]
    if wrong:
        top = int(model.semantics[:, 2].argmax())
        part, code = torch.full_like(part, int(model.part[top])), model.semantics[top].expand(2048, 3).clone()
    return _Given(_one_hot(part), code)


def test_exact_predictions_give_back_the_true_vertices(body_model):
    """Codes and parts read off the body's own vertices match those very vertices (or a vertex
    within a millimetre of its rest position: seams duplicate a few), and outliers and unsure points are dropped."""
    g = torch.Generator().manual_seed(0)
    vid = torch.randperm(body_model.semantics.shape[0], generator=g)[:500]
    logits = _one_hot(body_model.part[vid])
    logits[:50] = _one_hot(torch.full((50,), OUTLIER))
    logits[50:60] = 0.0  # uniform: probability 1/17
    got, w = correspondences(body_model, ScanStartOutput(logits, body_model.semantics[vid]))
    same = (body_model.semantics[got[60:]] - body_model.semantics[vid[60:]]).norm(dim=-1) < 1e-3  # cdist in float32
    assert bool(same.all()) and float((got[60:] == vid[60:]).float().mean()) > 0.95
    assert bool((w[:60] == 0).all()) and bool((w[60:] > 0.99).all())


def test_network_shapes_and_files(tmp_path):
    net = ScanStartNet(TINY)
    x = torch.randn(2, 300, 3) * 0.4
    out = net(x)
    assert out.part_logits.shape == (2, 300, OUTLIER + 1) and out.code.shape == (2, 300, 3)
    assert float(out.code.min()) >= 0 and float(out.code.max()) <= 1
    net.save(tmp_path / "n.safetensors", {"step": "3"})
    back = ScanStartNet.load(tmp_path / "n.safetensors")
    assert back.meta["step"] == "3" and back.config == TINY
    with torch.no_grad():
        assert torch.allclose(back(x).part_logits, net.eval()(x).part_logits, atol=1e-6)
    with pytest.raises(ValueError, match="not a scan-start checkpoint"):
        from safetensors.torch import save_file

        save_file({"a": torch.zeros(1)}, str(tmp_path / "other.safetensors"), metadata={"format": "x"})
        ScanStartNet.load(tmp_path / "other.safetensors")


def test_learned_start_on_true_correspondences_finds_a_crouch(body_model):
    """With the truth as its predictions, the learned path places a held-out crouching person
    that the fitter's search is known to miss (benchmarks: fit:naked:2:hard)."""
    from humanfield.data.synthetic import make_scan
    from humanfield.fit import FitConfig
    from humanfield.fit.scan import _fit_search, learned_candidates
    from humanfield.observe import scan_observation

    scan = make_scan(body_model, 100, "naked", resolution=128, poses="hard:crouch")
    obs = scan_observation(scan.mesh)
    config = FitConfig(start="learned", iters_full=60)
    given = _given_for(body_model, scan, obs, config)
    start = learned_candidates(obs, body_model, config, net=given)
    fit = _fit_search(body_model, obs, config, learned=start)
    v = scan.to_scan.inverse().compose(fit.to_body.inverse()).apply(fit.vertices.double())
    pve = float((v - scan.vertices).norm(dim=-1).mean())
    assert fit.report["converged"], fit.report.get("failure")
    assert pve < 0.02, pve
    assert "learned_start" in fit.report and [st["stage"] for st in fit.report["stages"][:2]] == ["corr", "corr refine"]


def test_a_wrong_learned_start_falls_back_to_the_search(body_model, monkeypatch):
    """Every point called the top of the head: the learned fit does not converge, the search
    runs and its fit is kept and reported (a person in the hand-set sampler's pose, whom the
    search finds on its own, so that the test is of the fallback)."""
    from humanfield.data.synthetic import make_scan
    from humanfield.fit import FitConfig
    import humanfield.fit.scan as fs
    from humanfield.observe import scan_observation

    scan = make_scan(body_model, 2, "naked", resolution=128)  # test_fit's scan
    obs = scan_observation(scan.mesh)
    config = FitConfig(start="learned", iters_pose=45, iters_full=30, retries=0)  # as fit-scan --effort 0.3 --retries 0
    wrong = _given_for(body_model, scan, obs, config, wrong=True)
    monkeypatch.setattr(fs, "scan_start_network", lambda path=None: wrong)
    fit = fs.fit_body(body_model, obs, config)
    v = scan.to_scan.inverse().compose(fit.to_body.inverse()).apply(fit.vertices.double())
    pve = float((v - scan.vertices).norm(dim=-1).mean())
    assert fit.report["fallback"]["kept"] == "search"
    assert fit.report["fallback"]["far_fraction_learned"] > config.fail_fraction
    assert fit.report["converged"] and pve < 0.02, pve


def _tiny_run(tmp_path, iterations: int):
    from humanfield.data.scan_data import ScanDataConfig
    from humanfield.models.scan_start_train import ScanRunConfig, ScanTrainConfig

    data = ScanDataConfig(points=512, dressed=0.0, holes=0, outliers=0.0, noise=(0.0, 0.0))
    train = ScanTrainConfig(iterations=iterations, batch=4, lr=5e-3, lr_final=1.0, pool=8, shard=8, val=4,
                            checkpoint_every=iterations, log_every=iterations)  # fmt: skip
    return ScanRunConfig(model=TINY, data=data, train=train)


def test_training_resumes_exactly(body_model, tmp_path):
    """20 steps in one go equal 10 steps, a restart, and 10 more (model, Adam and data order)."""
    from humanfield.models.scan_start_train import train

    run = _tiny_run(tmp_path, 20)
    a = train(body_model, run, tmp_path / "a", tmp_path / "data")
    train(body_model, run, tmp_path / "b", tmp_path / "data", iterations=10)
    b = train(body_model, run, tmp_path / "b", tmp_path / "data")
    na, nb = ScanStartNet.load(a), ScanStartNet.load(b)
    for (k, x), (_, y) in zip(na.state_dict().items(), nb.state_dict().items()):
        assert torch.allclose(x, y, atol=1e-6), k


def test_a_tiny_run_overfits_a_handful_of_scans(body_model, tmp_path):
    """Eight examples, 400 steps of a tiny network: the part labels of its own training points
    come out far better than chance (1/17) and than before training."""
    from humanfield.models.scan_start_train import batch_at, pool, train

    run = _tiny_run(tmp_path, 400)
    path = train(body_model, run, tmp_path / "run", tmp_path / "data")
    data = pool(body_model, tmp_path / "data", run.data, run.train, "train", run.train.pool)
    batch = batch_at(data, run.train, 0)
    torch.manual_seed(run.train.seed)
    before = ScanStartNet(run.model)
    after = ScanStartNet.load(path)
    with torch.no_grad():
        acc0 = float((before(batch["points"]).part_logits.argmax(-1) == batch["label"]).float().mean())
        acc1 = float((after(batch["points"]).part_logits.argmax(-1) == batch["label"]).float().mean())
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert acc1 > 0.5 and acc1 > acc0 + 0.3, (acc0, acc1)
    assert log[-1]["step"] == 400 and "val_part_accuracy" in log[-1]


def _shipped():
    from humanfield.models.scan_start import default_checkpoint

    return ScanStartNet.load(default_checkpoint()), json.loads(default_checkpoint().with_suffix(".json").read_text())


def test_the_shipped_checkpoint_agrees_with_its_stored_output():
    import sys

    sys.path.insert(0, str(ROOT / "scripts"))
    from ship_scan_start import reference_input

    net, prov = _shipped()
    ref = json.loads((ROOT / "tests" / "data" / "scan_start_reference.json").read_text())
    x = reference_input()
    assert torch.allclose(x[0, :8], torch.tensor(ref["points"]), atol=1e-5)  # the same input
    with torch.no_grad():
        out = net(x)
    assert torch.allclose(out.part_logits[0, :8], torch.tensor(ref["part_logits"]), atol=1e-3)
    assert torch.allclose(out.code[0, :8], torch.tensor(ref["code"]), atol=1e-4)
    agree = (out.part_logits[0].argmax(-1) == torch.tensor(ref["part_argmax_all"])).float().mean()
    assert float(agree) > 0.99
    assert prov["steps"] == int(net.meta["step"]) and prov["held_out"]["step"] == prov["steps"]


def test_the_shipped_network_finds_a_held_out_body_within_its_measured_error(body_model):
    """Bodies of the validation subjects (full scans and single views, as in training): the
    correspondences' error and the part accuracy are what the provenance says was measured
    on the held-out set (within sampling spread), not a number set here."""
    from humanfield.data.scan_data import ScanDataConfig, make_batch
    from humanfield.models.scan_start_train import evaluate

    net, prov = _shipped()
    # The held-out set the provenance's figures were measured on: its data options, validation subjects.
    measured = {k: v for k, v in prov["config"]["data"].items() if k not in ("batch_size", "split")}
    b = make_batch(body_model, ScanDataConfig.from_dict({**measured, "batch_size": 16, "split": "val"}), seed=12345, index=0)
    from humanfield.models.scan_start import OUTLIER as OUT

    data = {"points": b.points, "codes": b.codes, "label": torch.where(b.outlier, torch.full_like(b.part, OUT), b.part), "single": b.single}
    got = evaluate(net, body_model, data)
    held = prov["held_out"]
    assert got["part_accuracy"] > held["val_part_accuracy"] - 0.1, (got, held)
    assert got["corr_median_m"] < 1.3 * held["val_corr_median_m"] + 0.01, (got, held)


def test_training_people_sit_and_lie_as_asked(body_model):
    """The data's sitting and lying shares: sat people have both hips and knees flexed in the
    stated ranges (read back from the pose), lying people's trunk (pelvis to neck joint) is
    far from vertical, against the same people standing."""
    import math

    from humanfield.data.scan_data import ScanDataConfig, people

    names = ["root"] + list(body_model.joint_names)
    stand = people(body_model, ScanDataConfig(), 24, seed=3)
    sit = people(body_model, ScanDataConfig(sitting=1.0), 24, seed=3)
    lie = people(body_model, ScanDataConfig(lying=1.0), 24, seed=3)
    hip = sit.body_pose[:, body_model.joint_names.index("upperleg01.L")]
    assert torch.all((-hip[:, 0] >= 1.2 - 1e-5) & (-hip[:, 0] <= 1.7 + 1e-5)) and torch.all(hip[:, 1:].abs() < 1e-6)
    knee = sit.body_pose[:, body_model.joint_names.index("lowerleg01.R")].norm(dim=-1)
    assert torch.all((knee >= 1.2 - 1e-5) & (knee <= 1.9 + 1e-5))
    assert torch.equal(sit.global_orient, stand.global_orient)

    def tilt(p):
        with torch.no_grad():
            j = body_model(p).joints
        axis = j[:, names.index("neck01")] - j[:, names.index("root")]
        return torch.rad2deg(torch.acos((axis[:, 2] / axis.norm(dim=-1)).clamp(-1, 1)))

    assert float(tilt(stand).median()) < 25 and float(tilt(lie).min()) > 25 and float(tilt(lie).median()) > 50, (tilt(stand), tilt(lie))
    assert not math.isnan(float(tilt(lie).sum()))


def test_the_yaw_averaged_prediction_is_the_mean_over_turned_inputs():
    """_yaw_averaged against a naive loop: the network on each turned cloud, one at a time,
    probabilities and codes averaged; one turn is the network itself."""
    import math

    from humanfield.fit.scan import _yaw_averaged
    from humanfield.models.scan_start import ScanStartConfig, ScanStartNet

    torch.manual_seed(0)
    net = ScanStartNet(ScanStartConfig(grid=8, point_features=4, channels=(8, 8, 8), head=16)).eval()
    pts = torch.randn(2, 64, 3) * 0.3
    with torch.no_grad():
        one = _yaw_averaged(net, pts, 1)
        assert torch.allclose(one.part_logits, net(pts).part_logits)
        got = _yaw_averaged(net, pts, 3)
        probs, codes = [], []
        for k in range(3):
            a = 2 * math.pi * k / 3
            R = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
            out = net(pts @ R.T)
            probs.append(out.part_logits.softmax(-1))
            codes.append(out.code)
    assert torch.allclose(got.part_logits.exp(), torch.stack(probs).mean(0), atol=1e-5)
    assert torch.allclose(got.code, torch.stack(codes).mean(0), atol=1e-5)
