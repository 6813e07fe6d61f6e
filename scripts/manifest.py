#!/usr/bin/env python3
"""liploc data manifests (liploc.manifest/1): check them, and turn one into a Makefile
fragment of file targets (synth/preprocess -> train -> embed -> retrieve -> evaluate).

  python3 scripts/manifest.py check data-manifests/*.json
  python3 scripts/manifest.py mk data-manifests/exp_large.json --work work --bin target/release
  python3 scripts/manifest.py inputs work/exp_large/run     (what a run was trained from)

Schema: see data-manifests/README.md. Only the standard library is used."""
import hashlib
import json
import sys

FORMAT = "liploc.manifest/1"
KINDS = {"kitti", "semantickitti", "kitti360", "kitti-raw", "synthetic"}
CAMERAS = {"perspective", "fisheye-release", "fisheye-calibrated"}
REQUIRED = ["format", "name", "description", "dataset", "train_sequences", "eval", "preprocess", "model", "train", "protocol"]


def fail(path, msg):
    sys.exit(f"{path}: {msg}")


def load(path):
    try:
        with open(path) as f:
            m = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        fail(path, f"cannot read manifest: {e}")
    for k in REQUIRED:
        if k not in m:
            fail(path, f"missing field '{k}'")
    if m["format"] != FORMAT:
        fail(path, f"format {m['format']!r}, expected {FORMAT!r}")
    if m["dataset"].get("kind") not in KINDS:
        fail(path, f"dataset.kind must be one of {sorted(KINDS)}")
    if m["dataset"]["kind"] != "synthetic" and "root_var" not in m["dataset"]:
        fail(path, "dataset.root_var (e.g. KITTI_ROOT) is required for real datasets")
    if m["protocol"] not in ("unseen-places", "known-map"):
        fail(path, "protocol must be unseen-places or known-map")
    for old in ("camera_input", "lidar_input"):
        if old in m.get("train", {}):
            fail(path, f"train.{old} (HxW) is now train.{old}_size, written WxH like every image size")
    cams = m.get("cameras")
    if cams is not None and (not isinstance(cams, list) or not cams or any(c not in CAMERAS for c in cams)):
        fail(path, f"cameras must be a non-empty list of {sorted(CAMERAS)}")
    if m["preprocess"].get("camera", "perspective") not in CAMERAS:
        fail(path, f"preprocess.camera must be one of {sorted(CAMERAS)}")
    if any(c != "perspective" for c in (cams or [m["preprocess"].get("camera", "perspective")])):
        kind = m["dataset"]["kind"]
        if not (kind == "kitti360" or (kind == "synthetic" and m["dataset"].get("layout", "kitti360") == "kitti360")):
            fail(path, "fisheye cameras are KITTI-360's: dataset kitti360 or synthetic with layout kitti360")
        if kind == "synthetic" and not m.get("synth", {}).get("fisheye_scale"):
            fail(path, "fisheye cameras on the synthetic world need synth.fisheye_scale (they are rendered only then)")
    lengths = m.get("sequence_lengths", [])
    if not isinstance(lengths, list) or any(not isinstance(x, int) or isinstance(x, bool) or x < 2 for x in lengths):
        fail(path, "sequence_lengths is a list of whole numbers >= 2 (query frames fused per search)")
    for e in m["eval"]:
        for k in ("query", "database"):
            if k not in e:
                fail(path, f"eval entries need '{k}'")
        ref = e.get("reference")
        if ref is not None and (len(ref) != 3):
            fail(path, "eval.reference is [R@1, R@5, R@20] (null where the paper gives none)")
    if m["dataset"]["kind"] == "synthetic":
        drives = m.get("synth", {}).get("drives", {})
        for s in m["train_sequences"] + [e["query"] for e in m["eval"]] + [e["database"] for e in m["eval"]]:
            if s not in drives:
                fail(path, f"sequence {s} has no entry in synth.drives")
    return m


def shared_worlds(m, path, required=True):
    """The training drives whose poses share one world frame, for cross-drive pairs:
    train.shared_worlds as given, or on the synthetic world the drives of each town
    (none is an error only where train.cross_drive asks for the pairs)."""
    worlds = m["train"].get("shared_worlds")
    if worlds is None and m["dataset"]["kind"] == "synthetic":
        towns = {}
        for s in m["train_sequences"]:
            towns.setdefault(m["synth"]["drives"][s]["town"], []).append(s)
        worlds = [w for w in towns.values() if len(w) > 1]
    if not worlds and required:
        fail(path, "train.cross_drive needs drives that share a world: train.shared_worlds [[seq, seq], ...]")
    return worlds or []


def mk(path, work, bin_dir):
    m = load(path)
    name = m["name"]
    w = f"{work}/{name}"
    ds = m["dataset"]
    kind = ds["kind"]
    pre = m["preprocess"]
    out = [f"# generated from {path} by scripts/manifest.py; do not edit", ""]
    seqs = sorted(set(m["train_sequences"] + [e["query"] for e in m["eval"]] + [e["database"] for e in m["eval"]]))
    # `cameras`: the same experiment once per camera input, each in $(WORK)/<name>/<camera>/,
    # one table for all; without it, one run with `preprocess.camera` in $(WORK)/<name>/.
    cameras = m.get("cameras") or [pre.get("camera", "perspective")]
    per_camera = "cameras" in m
    pre_flags = f"--camera-size {pre.get('camera_size', '224x224')}"
    if pre.get("camera_resize"):
        pre_flags += f" --camera-resize {pre['camera_resize']}"
    if pre.get("distance_threshold_m") is not None:
        pre_flags += f" --distance-threshold {pre['distance_threshold_m']}"
    if not pre.get("crop", True):
        pre_flags += " --no-crop"

    def vdir(cam):
        return f"{w}/{cam}" if per_camera else w

    def frames(s, cam):
        return f"{vdir(cam)}/frames/{s}.mcap"

    def camera_flag(cam):
        return "" if cam == "perspective" else f" --camera {cam}"

    if kind == "synthetic":
        syn = m["synth"]
        root = f"{w}/synth"
        prep_kind = "kitti360" if syn.get("layout", "kitti360") == "kitti360" else "kitti"
        for s in seqs:
            d = syn["drives"][s]
            flags = (f"--layout {syn.get('layout', 'kitti360')} --sequences {s} --frame-count {syn['frames']} "
                     f"--blocks {syn.get('blocks', 5)} --image-scale {syn.get('image_scale', 0.5)} "
                     f"--style {d.get('style', 'downtown')} --town {d['town']} --route-seed {d['route_seed']} "
                     f"--time-of-day {d.get('time_of_day', 12)} --lane-offset {d.get('lane_offset', 0)} "
                     f"--parked-cars-seed {d.get('parked_cars_seed', 0)} --seed {d.get('seed', 1)} -q")
            if d.get("palette"):
                flags += f" --palette {d['palette']}"
            if d.get("reverse"):
                flags += " --reverse"
            if syn.get("fisheye_scale"):
                flags += f" --fisheye --fisheye-scale {syn['fisheye_scale']}"
            # Each drive into its own folder: drives of one experiment never overwrite each
            # other. The raw world (about 0.7 GB a drive) is only the preprocessor's input and
            # is regenerated bit for bit from its seeds, so it goes once the frames exist
            # (KEEP_SYNTH=1 keeps it).
            # One world, preprocessed once per camera (a grouped target: one recipe makes all).
            targets = " ".join(frames(s, c) for c in cameras)
            out += [f"{targets} &: | {bin_dir}/liploc-synth {bin_dir}/liploc-preprocess",
                    f"\trm -rf {root}-{s}",
                    f"\t{bin_dir}/liploc-synth --out {root}-{s} {flags}"]
            out += [f"\tmkdir -p {vdir(c)}/frames && {bin_dir}/liploc-preprocess --dataset {prep_kind} --root {root}-{s} "
                    f"--sequence {s} {pre_flags}{camera_flag(c)} --out {frames(s, c)} -q" for c in cameras]
            out += [f"\t[ -n \"$(KEEP_SYNTH)\" ] || rm -rf {root}-{s}", ""]
    else:
        # Which dataset each sequence comes from: training from `dataset` (and
        # `extra_train`), evaluation from `eval_dataset` when given (zero-shot).
        source = {s: ds for s in m["train_sequences"]}
        extra = m.get("extra_train")
        if extra:
            for s in extra["sequences"]:
                source[s] = extra
            seqs = sorted(set(seqs) | set(extra["sequences"]))
        for e in m["eval"]:
            for s in (e["query"], e["database"]):
                source.setdefault(s, m.get("eval_dataset", ds))
        stride = pre.get("frames_stride")
        for s in seqs:
            src = source[s]
            var = src["root_var"]
            flags = pre_flags + (f" --shard 0/{stride}" if stride and s in m["train_sequences"] else "")
            for c in cameras:
                out += [f"{frames(s, c)}: | {bin_dir}/liploc-preprocess",
                        f"\t@test -n \"$({var})\" || {{ echo 'error: {var} is not set: make table-{name} {var}=/path/to/dataset' >&2; exit 2; }}",
                        f"\t{bin_dir}/liploc-preprocess --dataset {src['kind']} --root \"$({var})\" --sequence {s} {flags}{camera_flag(c)} --out $@ -q", ""]
    reports = []
    for cam in cameras:
        v = vdir(cam)
        label = f"{name} ({cam})" if per_camera else name
        t = m["train"]
        train_flags = f"--model {m['model']} --recipe {m.get('recipe', 'liploc')}"
        for k, flag in [("loss", "--loss"), ("epochs", "--epochs"), ("batch", "--batch"), ("camera_input_size", "--camera-input-size"),
                        ("lidar_input_size", "--lidar-input-size"), ("lr_camera", "--lr-camera"), ("lr_lidar", "--lr-lidar"),
                        ("lr_head", "--lr-head"), ("max_steps", "--max-steps"), ("seed", "--seed"), ("lidar_augment", "--lidar-augment"),
                        ("augment", "--augment"), ("val_fraction", "--val-fraction"), ("pooling", "--pooling"),
                        ("gem_p", "--gem-p"), ("vlad_clusters", "--vlad-clusters"), ("positive_radius_m", "--positive-radius"),
                        ("batch_drives", "--batch-drives"), ("average_from", "--average-from"),
                        ("range_prediction", "--range-prediction"), ("mirror", "--mirror"),
                        ("weight_decay", "--weight-decay"), ("cross_drive", "--cross-drive"),
                        ("camera_shadows", "--camera-shadows"), ("lr_schedule", "--lr-schedule"),
                        ("head_dropout", "--head-dropout"), ("camera_augment", "--camera-augment"),
                        ("camera_normalise", "--camera-normalise")]:
            if t.get(k) is not None:
                train_flags += f" {flag} {t[k]}"
        # The unseen recipe pairs across drives wherever drives share a world.
        if t.get("cross_drive") is not None or m.get("recipe") == "unseen":
            for world in shared_worlds(m, path, required=t.get("cross_drive") is not None):
                train_flags += " --shared-world " + ",".join(world)
        if t.get("init_camera_var"):
            train_flags += f" --init-camera \"$({t['init_camera_var']})\" --init-lidar \"$({t['init_camera_var']})\""
        train_seqs = m["train_sequences"] + (m.get("extra_train") or {}).get("sequences", [])
        train_frames = " ".join(frames(s, cam) for s in train_seqs)
        run = f"{v}/run"
        init_dep = ""
        if t.get("init_from_experiment"):
            init = f"{work}/{t['init_from_experiment']}/run/model.safetensors"
            train_flags += f" --init-release {init}"
            init_dep = " " + init
        # `complete` appears only when training finished, and records the inputs (blake3 of
        # each frames file) the run was trained from. An interrupted run resumes from its last
        # completed epoch; a run whose flags changed (the key) or whose frames changed (resume
        # refuses them) starts over.
        key = hashlib.sha256(f"{train_flags} {train_frames}".encode()).hexdigest()[:16]
        out += [f"{run}/complete: {train_frames}{init_dep} {path} | {bin_dir}/liploc-train",
                f"\tif [ -f {run}/state/latest ] && [ \"$$(cat {v}/train-key 2>/dev/null)\" = {key} ] "
                f"&& {bin_dir}/liploc-train --resume {run} -q; then :; "
                f"else echo {key} > {v}/train-key && "
                f"{bin_dir}/liploc-train --frames {train_frames} --out {run} {train_flags} --force; fi",
                f"\t$(PYTHON) scripts/manifest.py inputs {run} > $@.tmp && mv $@.tmp $@", ""]
        for e in m["eval"]:
            q, d = e["query"], e["database"]
            for direction, qm, dm in [("2d3d", "camera", "lidar"), ("3d2d", "lidar", "camera")]:
                qe, de = f"{v}/emb/{q}.{qm}.emb.safetensors", f"{v}/emb/{d}.{dm}.emb.safetensors"
                topk = f"{v}/topk/{q}-{d}.{direction}.topk.safetensors"
                rep = f"{v}/reports/{q}-{d}.{direction}"
                ref = e.get("reference") if direction == "2d3d" else e.get("reference_3d2d")
                ref_flag = ""
                if ref is not None:
                    ref_flag = " --reference " + ",".join("nan" if x is None else str(x) for x in ref)
                out += [f"{topk}: {qe} {de}", f"\tmkdir -p {v}/topk",
                        f"\t{bin_dir}/liploc-retrieve --query {qe} --database {de} --k 25 --out $@ -q", ""]
                # Release-recipe experiments also carry the release's own scoring (raw dot
                # product, translation y and z), which is what the paper's numbers measure.
                release_deps, release_flag = "", ""
                if m.get("recipe") == "release":
                    dot = topk.replace(".topk.", ".dot.topk.")
                    out += [f"{dot}: {qe} {de}", f"\tmkdir -p {v}/topk",
                            f"\t{bin_dir}/liploc-retrieve --query {qe} --database {de} --k 25 --similarity dot --out $@ -q", ""]
                    release_deps, release_flag = f" {dot}", f" --release-topk {dot}"
                out += [f"{rep}/report.json: {topk}{release_deps}",
                        f"\t{bin_dir}/liploc-evaluate --topk {topk} --query {qe} --database {de} --out {rep} "
                        f"--name \"{label}\" --query-frames {frames(q, cam)} --database-frames {frames(d, cam)}{ref_flag}{release_flag} -q", ""]
                reports.append(rep)
                # Sequence fusion over L query frames (liploc-retrieve --sequence-length),
                # each length given in advance by the manifest, reported beside one frame.
                for length in m.get("sequence_lengths", []):
                    topk_l = topk.replace(".topk.", f".seq{length}.topk.")
                    rep_l = f"{rep}.seq{length}"
                    out += [f"{topk_l}: {qe} {de}", f"\tmkdir -p {v}/topk",
                            f"\t{bin_dir}/liploc-retrieve --query {qe} --database {de} --k 25 --sequence-length {length} --out $@ -q", "",
                            f"{rep_l}/report.json: {topk_l}",
                            f"\t{bin_dir}/liploc-evaluate --topk {topk_l} --query {qe} --database {de} --out {rep_l} "
                            f"--name \"{label}, sequence of {length}\" --query-frames {frames(q, cam)} --database-frames {frames(d, cam)} -q", ""]
                    reports.append(rep_l)
        embs = set()
        for e in m["eval"]:
            embs.add((e["query"], "camera"))
            embs.add((e["query"], "lidar"))
            embs.add((e["database"], "camera"))
            embs.add((e["database"], "lidar"))
        for s, mod in sorted(embs):
            out += [f"{v}/emb/{s}.{mod}.emb.safetensors: {run}/complete {frames(s, cam)}",
                    f"\tmkdir -p {v}/emb",
                    f"\t{bin_dir}/liploc-embed --checkpoint {run} --frames {frames(s, cam)} --modality {mod} --out $@ -q", ""]
    out += [f"{w}/table.md: " + " ".join(f"{r}/report.json" for r in reports),
            f"\t{bin_dir}/liploc-evaluate table " + " ".join(reports) + " --out $@", "",
            f"REPORTS_{name} := " + " ".join(reports), ""]
    print("\n".join(out))


def inputs(run):
    """The frames files a run was trained from, with their blake3, from its config.json."""
    try:
        with open(f"{run}/config.json") as f:
            config = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        fail(run, f"not a liploc run directory: {e}")
    if not str(config.get("format", "")).startswith("liploc.checkpoint/"):
        fail(run, f"config.json has format {config.get('format')!r}, not liploc.checkpoint")
    for i in config["inputs"]:
        print(f"{i['blake3']}  {i['path']}")


def main():
    if len(sys.argv) == 3 and sys.argv[1] == "inputs":
        inputs(sys.argv[2])
        return
    if len(sys.argv) < 3 or sys.argv[1] not in ("check", "mk"):
        sys.exit(__doc__)
    if sys.argv[1] == "check":
        for p in sys.argv[2:]:
            load(p)
        print(f"{len(sys.argv) - 2} manifests ok")
        return
    args = sys.argv[2:]
    work = args[args.index("--work") + 1] if "--work" in args else "work"
    bin_dir = args[args.index("--bin") + 1] if "--bin" in args else "target/release"
    mk(args[0], work, bin_dir)


if __name__ == "__main__":
    main()
