"""ImpHMR: the regressor's speed and ESV (entanglement) against the fit."""

from __future__ import annotations

import json
import sys
import time

import torch


def case_imphmr_speed(photos: int = 50) -> dict:
    """ImpHMR timings: the network from its input to body parameters at batch 1 (frames per
    second, median of 50 runs after 5) for feature maps of 1, 2, 4 and 6 rays a side (the
    seed's speed table; timing needs no trained weights), Baseline-PTN at 4; and ``regress``
    end to end on ``photos`` renders (detector included, the model loaded once)."""
    import dataclasses

    import numpy as np

    from humanfield.models.imphmr import ImpHMR, ImpHMRConfig, default_checkpoint

    torch.manual_seed(0)
    res: dict = {"case": f"imphmr-speed-{photos}", "threads": torch.get_num_threads()}
    base = ImpHMRConfig()
    x = torch.randn(1, 34, base.input_size, base.input_size)
    for field, rays in (("field", 1), ("field", 2), ("field", 4), ("field", 6), ("ptn", 4)):
        net = ImpHMR(dataclasses.replace(base, rays=rays, field=field)).eval()
        with torch.no_grad():
            for _ in range(5):
                net(x)
            ts = []
            for _ in range(50):
                t = time.perf_counter()
                net(x)
                ts.append(time.perf_counter() - t)
        res[f"{field}_rays{rays}_fps"] = 1.0 / float(np.median(ts))
    if default_checkpoint().is_file():
        # The shipped network (its lifting path included) and the regressor's inverse kinematics
        # onto the lifted landmarks, at batch 1 (median of 20 after 3).
        from humanfield.body import load_body_model
        from humanfield.models.imphmr import IK_STEPS, lift_ik, predict_params
        from humanfield.models.imphmr_train import BodyHead, load_network

        net, _ = load_network(default_checkpoint())
        head = BodyHead(load_body_model())
        xs = torch.rand(1, 34, net.cfg.input_size, net.cfg.input_size)
        tn, ti = [], []
        for k in range(23):
            t = time.perf_counter()
            p = predict_params(net, xs)
            t1 = time.perf_counter()
            if "lifted" in p:
                lift_ik(head, p, IK_STEPS)
            if k >= 3:
                tn.append(t1 - t)
                ti.append(time.perf_counter() - t1)
        res["shipped_network_fps"] = 1.0 / float(np.median(tn))
        res["shipped_ik_steps"], res["shipped_ik_ms_batch1"] = IK_STEPS, 1000 * float(np.median(ti))
        res["shipped_regressor_fps_batch1"] = 1.0 / (float(np.median(tn)) + float(np.median(ti)))
    if default_checkpoint().is_file() and photos:
        from humanfield.body import load_body_model
        from humanfield.data.synthetic import make_photo
        from humanfield.fit.photo import photo_camera
        from humanfield.models.imphmr import Regressor
        from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

        from humanfield.metrics import pa_mpjpe

        model = load_body_model()
        reg = Regressor.load(model, __import__("os").environ.get("HUMANFIELD_IMPHMR"))
        sps = [make_photo(model, 500 + i, poses="mocap", split="test") for i in range(photos)]
        # "full": the default detector (the mirrored second pass, up to 4 people); "quick":
        # regress --quick (one pass, the first person found).
        # Detection as regress does it: every core, one detector per thread.
        from humanfield.observe.photo import observe_photos

        for mode, flip, people in (("full", True, 4), ("quick", False, 1)):
            t = time.perf_counter()
            found = observe_photos([Photo(sp.rgb) for sp in sps], lambda: MediapipeDetector(flip=flip, parallel=False), max_people=people)
            obs = [o for o in found if not isinstance(o, NoPersonError)]
            kept = [sp for sp, o in zip(sps, found) if not isinstance(o, NoPersonError)]
            t_det = time.perf_counter() - t
            cams = [photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)[0] for sp in kept]
            t = time.perf_counter()
            bodies, timing = reg.predict(obs, cams)
            t_reg = time.perf_counter() - t
            errs = []
            with torch.no_grad():
                for sp, body, cam in zip(kept, bodies, cams):
                    rj = cam.world_to_camera(model(body).keypoints["coco17"].float())[0].double()
                    errs.append(1000 * float(pa_mpjpe(rj, sp.camera.world_to_camera(sp.coco17[None].float())[0].double())))
            res[mode] = {"photos": photos, "photos_without_a_person": photos - len(kept), "detect_s": t_det, "regress_s": t_reg,
                         "network_ms_batch": timing["network_ms"], "ik_steps": reg.ik_steps, "ik_ms_batch": timing["ik_ms"], "photos_per_second_end_to_end": photos / (t_det + t_reg),
                         "photos_per_second_without_detector": photos / t_reg, "regressor_pa_mpjpe_mm_mean": float(np.mean(errs))}  # fmt: skip
        # The CLI on the same photos as files, in-process (model loaded once): detection,
        # regression and every output written (params.json, body.ply, the overlay render).
        import tempfile

        from PIL import Image

        from humanfield.cli.main import main as cli

        with tempfile.TemporaryDirectory() as tmp:
            files = []
            for k, sp in zip(range(len(kept)), kept):
                files.append(f"{tmp}/p{k:03d}.png")
                Image.fromarray(sp.rgb).save(files[-1])
            t = time.perf_counter()
            rc = cli(["regress", *files, "--out", f"{tmp}/out", "--quick"])
            dt = time.perf_counter() - t
            res["cli_quick"] = {"photos": len(files), "exit": rc, "seconds": dt, "photos_per_second": len(files) / dt}
    return res


def case_esv(subjects: int = 4, views: int = 12) -> dict:
    """ESV (the mean over the 6 phenotypes of their std over viewing directions), two ways, on
    ``subjects`` people in held-out (test-subject) mocap poses with population shapes:

    - photo views (every method): the person photographed from ``views`` directions around
      them (make_photo's ``turn``), each photo through the detector and then each regressor
      alone, and the fit-only pipeline (fit_photo from its usual starts);
    - rendered views (the networks only, the seed's definition): the feature field (or PTN
      volume) of the first photo rendered from 360 directions, each regressed.

    Regressors: $HUMANFIELD_ESV_NETS, comma-separated name=checkpoint[@phenotypes] (default: the
    shipped ImpHMR with its own phenotypes, and with the shipped phenotype network's,
    ``@default``; rendered views always read the field's own). A constant shape has ESV 0, so
    each row also holds the phenotypes' mean absolute error against the truth."""
    import math
    import os

    import numpy as np

    from humanfield.body import load_body_model
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.metrics import esv
    from humanfield.models.imphmr import Regressor, default_checkpoint, split_params
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

    model = load_body_model()
    det = MediapipeDetector()
    lm = default_landmarks(model)
    from humanfield.models.phenotype_net import CHECKPOINT as PHENOTYPES

    spec = os.environ.get("HUMANFIELD_ESV_NETS") or f"imphmr={default_checkpoint()}" + (f",imphmr+phenotypes={default_checkpoint()}@default" if PHENOTYPES.is_file() else "")
    regs = {}
    for item in spec.split(","):
        name, path = item.split("=", 1)
        path, _, phen = path.partition("@")  # "@default" or "@FILE": the phenotypes from a phenotype network
        regs[name] = Regressor.load(model, path, phenotypes=phen or None)
    methods = list(regs) + ["fit-only"]
    photo_shapes = {m: [] for m in methods}
    rendered = {m: [] for m in regs}
    truth, per_subject = [], []
    t0 = time.perf_counter()
    for seed in range(600, 600 + subjects):
        got = {m: [] for m in methods}
        rend = {}
        for k in range(views):
            sp = make_photo(model, seed, poses="mocap", split="test", turn=2 * math.pi * k / views)
            try:
                obs = observe_photo(Photo(sp.rgb), det)
            except NoPersonError:
                continue
            cam, _ = photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)
            for name, reg in regs.items():
                (body,), _ = reg.predict([obs], [cam])
                got[name].append(body.shape[0].float())
                if name not in rend:  # the subject's first photo, rendered from 360 directions
                    x, _ = reg.inputs([obs])
                    with torch.no_grad():
                        z, _, lifted = reg.net.encoder(x)
                        phi = 2 * math.pi * torch.arange(360) / 360
                        lifted = lifted.expand(360, -1, -1) if lifted is not None else None
                        rend[name] = split_params(reg.net.view(z.expand(360, -1), lifted, phi)[1])["shape"]
            fit = fit_photo(model, obs, cam, landmarks=lm)
            got["fit-only"].append(fit.params.shape[0].detach().float())
        if min(len(v) for v in got.values()) < 2:
            continue
        truth.append(sp.params.shape[0].float())
        for name in regs:
            rendered[name].append(rend[name])
        row = {"seed": seed, "views_found": len(got["fit-only"])}
        for m in methods:
            S = torch.stack(got[m])
            photo_shapes[m].append(S)
            row[f"{m}_esv"] = float(esv(S[None]))
            row[f"{m}_shape_mae"] = float((S - truth[-1]).abs().mean())
        for name in regs:
            row[f"{name}_rendered_esv"] = float(esv(rend[name][None]))
        per_subject.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    res = {"case": f"esv-{subjects}-{views}", "seconds": time.perf_counter() - t0, "subjects": len(truth), "views": views,
           "networks": {k: str(v) for k, v in (i.split("=", 1) for i in spec.split(","))}}  # fmt: skip
    for m in methods:
        res[f"photo_esv_{m}"] = float(np.mean([float(esv(S[None])) for S in photo_shapes[m]])) if photo_shapes[m] else None
        res[f"shape_mae_{m}"] = float(np.mean([float((S - t).abs().mean()) for S, t in zip(photo_shapes[m], truth)])) if truth else None
    for m in regs:
        res[f"rendered_esv_{m}"] = float(esv(torch.stack(rendered[m]))) if truth else None
    res["per_subject"] = per_subject
    return res
