//! `liploc-localize`: place camera images in a saved LiDAR map.

use anyhow::Context;
use clap::builder::PossibleValuesParser;
use clap::Parser;
use liploc_checkpoint::{load_checkpoint, Checkpoint, BEST_WEIGHTS, WEIGHT_FILES};
use liploc_cli::{
    one_of, progress_bar, usage, Device, Index, IvfArgs, QuietArg, SequenceArgs, ThreadsArg,
};
use liploc_core::map::Map;
use liploc_core::names::Named;
use liploc_core::provenance::{hash_file, InputHash, Provenance};
use liploc_localize::output::{
    write_outputs, LocalizationRecord, Timing, LOCALIZATION_FORMAT, RECORD_FILE,
};
use liploc_localize::{
    bag_camera_topic, camera_input, check_map, embed_bag, embed_frames, embed_images, image_files,
    CameraPrep, MapIndex, Queries, SearchParams,
};
use liploc_model::device::{check_cuda, on_backend, BackendTask};
use liploc_search::Similarity;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-localize",
    version,
    about = "Place camera images in a saved LiDAR map (liploc.map/1), one by one or as a sequence",
    after_help = "Examples:\n  \
liploc-localize --checkpoint runs/demo --map maps/town.map.safetensors --images photos/ --out loc/photos\n  \
liploc-localize --checkpoint runs/demo --map maps/town.map.safetensors --frames frames/1.mcap \\\n      \
--sequence-length 10 --out loc/drive-1\n\n\
Images (PNG or JPEG, any size; a folder gives its files sorted by name, the sequence order) are \
stretched to the checkpoint's frames camera size by the rule its frames were made with \
(preprocessing.camera_resize; nothing is cropped), then embedded with the checkpoint's own input \
transforms. The estimate of a query is the pose of its best map entry.\n\n\
Writes OUT/poses.jsonl (one object per query), OUT/localization.mcap (/camera/image, \
/localization/pose, /ground_truth/pose, /map/poses for Foxglove) and OUT/localization.json.\n\n\
Large maps: --index ivf searches an approximate index of the map saved beside it (MAP.ivf, or \
--index-file), built on the first run and memory-mapped on the next, so the map's vectors are \
never decoded and a million-entry map opens in well under a second (docs/results/scale.md). \
Built, it chooses its own settings for --target-agreement on a sample of the map's entries and \
reports the agreement it measured. --index auto (the default) uses a saved index, builds one \
where that costs less than the exact search of these queries, and searches exactly otherwise."
)]
struct Args {
    /// Run directory written by liploc-train (the one the map was built with).
    #[arg(long, value_name = "RUN_DIR")]
    checkpoint: PathBuf,
    /// Map file (liploc.map/1, from liploc-embed map).
    #[arg(long, value_name = "FILE")]
    map: PathBuf,
    /// Query images: PNG/JPEG files and folders of them, in sequence order.
    #[arg(long, num_args = 1.., value_name = "PATH", required_unless_present_any = ["frames", "bag"], conflicts_with_all = ["frames", "bag"])]
    images: Vec<PathBuf>,
    /// Query frames file (liploc.frames MCAP): its camera images, with ground truth.
    #[arg(long, value_name = "FILE", conflicts_with = "bag")]
    frames: Option<PathBuf>,
    /// Query images straight from a recording (ROS 2 bag in MCAP storage, or ROS 1
    /// .bag): its camera topic's images, stamped with their header stamps, so that
    /// localization.mcap plays beside the recording in Foxglove.
    #[arg(long, value_name = "PATH")]
    bag: Option<PathBuf>,
    /// --bag: the sensor_msgs/Image or CompressedImage topic (default: the only one).
    #[arg(long, value_name = "TOPIC", requires = "bag")]
    camera_topic: Option<String>,
    /// Output directory: new, or a previous liploc-localize output (replaced whole).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Map entries kept per query.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..=1000))]
    k: u32,
    /// cosine (normalise, then dot) or dot (raw dot product, the release's).
    #[arg(long, default_value = "cosine", value_parser = one_of::<Similarity>())]
    similarity: Similarity,
    #[command(flatten)]
    sequence: SequenceArgs,
    /// Search method.
    #[arg(long, default_value = "auto", value_parser = one_of::<Index>())]
    index: Index,
    #[command(flatten)]
    ivf: IvfArgs,
    /// Which weights of the run: model.safetensors (best) or last.safetensors.
    #[arg(long, default_value = BEST_WEIGHTS, value_parser = PossibleValuesParser::new(WEIGHT_FILES))]
    weights: String,
    /// Images per forward pass.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
    batch: u32,
    /// Where the model runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    device: Device,
    #[command(flatten)]
    threads: ThreadsArg,
    #[command(flatten)]
    quiet: QuietArg,
}

/// `--out` may be new, or a previous localization (its record says so); anything else is
/// refused before any work.
fn check_replaceable(out: &Path) -> anyhow::Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if liploc_io::atomic::holds_format(out, RECORD_FILE, LOCALIZATION_FORMAT.name) {
        return Ok(());
    }
    Err(usage(format!(
        "--out {} exists and is not a liploc-localize output (no {RECORD_FILE} of format {}); give a new directory",
        out.display(),
        LOCALIZATION_FORMAT.name
    )))
}

fn run(a: Args) -> anyhow::Result<()> {
    a.threads.apply()?;
    check_replaceable(&a.out)?;
    let _writer = liploc_cli::lock_output(&a.out, "liploc-localize")?;
    if let Device::Cuda(index) = a.device {
        check_cuda(index, "liploc-localize").map_err(anyhow::Error::msg)?;
    }
    on_backend(a.device.cuda_index(), Localize(&a))
}

struct Localize<'a>(&'a Args);

impl BackendTask for Localize<'_> {
    type Output = anyhow::Result<()>;
    fn run<B: burn::tensor::backend::Backend>(self, device: &B::Device) -> Self::Output {
        run_on::<B>(self.0, device)
    }
}

fn run_on<B: burn::tensor::backend::Backend>(a: &Args, device: &B::Device) -> anyhow::Result<()> {
    let started = Instant::now();
    // Each input's errors name the flag that gave it (the error itself names the file).
    let params = SearchParams {
        k: a.k as usize,
        sequence_length: a.sequence.sequence_length as usize,
        sequence_speeds: a.sequence.sequence_speeds.clone(),
        nprobe: a.ivf.nprobe,
    };
    let read_started = Instant::now();
    let (mut map, identity) = match a.index {
        Index::Exact => (Map::read(&a.map).context("--map")?, String::new()),
        // The vectors are searched through a saved index: not decoded unless needed.
        Index::Ivf | Index::Auto => Map::read_entries(&a.map).context("--map")?,
    };
    let files = match &a.frames {
        Some(_) => Vec::new(),
        None => image_files(&a.images)?,
    };
    let recording = match &a.bag {
        Some(b) => {
            let rec = liploc_rosbag::Recording::open(b)
                .with_context(|| format!("--bag {}", b.display()))?;
            let topic = bag_camera_topic(&rec, a.camera_topic.as_deref())?;
            Some((rec, topic))
        }
        None => None,
    };
    let total = match (&a.frames, &recording) {
        (Some(f), _) => liploc_core::frames::FramesReader::open(f)?.len(),
        (None, Some((_, topic))) => topic.count as usize,
        (None, None) => files.len(),
    };
    // A saved IVF index lives beside the map unless --index-file says otherwise.
    let mut beside_map = a.map.clone().into_os_string();
    beside_map.push(".ivf");
    let spec = a.ivf.spec(
        a.index,
        a.similarity,
        Some(PathBuf::from(beside_map)),
        || Ok(identity),
    )?;
    spec.check(&params)?;
    let posed = map.poses.iter().filter(|p| p.is_some()).count();
    let (spec, why) = spec.resolve(&params, posed, map.dim, total);
    if let Some(why) = &why {
        if !a.quiet.quiet {
            eprintln!("--index auto: {} ({why})", spec.kind.name());
        }
        if spec.kind == Index::Exact {
            map = Map::read(&a.map).context("--map")?;
        }
    }
    let map_read_s = read_started.elapsed().as_secs_f64();
    let ck: Checkpoint<B> =
        load_checkpoint(&a.checkpoint, &a.weights, device).context("--checkpoint")?;
    check_map(&ck, &a.checkpoint, &a.weights, &map, &a.map)?;
    let config = a.checkpoint.join("config.json");
    let prep = CameraPrep::from_preprocessing(&ck.config.preprocessing, &config)?;
    let camera = camera_input(&ck.config.preprocessing, &config)?;
    if a.frames.is_none() && camera.is_fisheye() {
        return Err(usage(format!(
            "{} was trained on KITTI-360's {} fisheye pair; --images and --bag take single \
             perspective images: give --frames made by liploc-preprocess --camera {}",
            a.checkpoint.display(),
            camera.name(),
            camera.name()
        )));
    }
    let bar = progress_bar(
        Some(total as u64),
        a.quiet.quiet,
        "{bar:40} {pos}/{len} queries {per_sec}",
    );
    let progress = |n: usize| bar.set_position(n as u64);
    let batch = a.batch as usize;
    let embed_started = Instant::now();
    let queries: Queries = match (&a.frames, &recording) {
        (Some(f), _) => embed_frames(&ck, f, camera, prep, batch, device, progress)?,
        (None, Some((rec, topic))) => embed_bag(&ck, rec, topic, prep, batch, device, progress)?,
        (None, None) => embed_images(&ck, &files, prep, batch, device, progress)?,
    };
    let embed_s = embed_started.elapsed().as_secs_f64();
    bar.finish_and_clear();
    // Opened once the queries are embedded: an index built here chooses its settings on
    // them.
    let open_started = Instant::now();
    let log = |line: &str| {
        if !a.quiet.quiet {
            eprintln!("{line}");
        }
    };
    let vectors = || match spec.kind {
        // Read with its vectors only when the saved index must be (re)built.
        Index::Ivf => Ok(Map::read(&a.map)?.vectors),
        _ => Ok(map.vectors.clone()),
    };
    let index = MapIndex::open(&map, &spec, params.k, Some(&queries.vectors), vectors, log)
        .context("--index-file")?;
    if let Some(m) = index.measured() {
        log(&m.summary());
        // Seen even with --quiet: the results are not what the target asked for.
        if let Some(w) = m.warning() {
            eprintln!("{w}");
        }
    }
    let open_s = open_started.elapsed().as_secs_f64() + map_read_s;
    let search_started = Instant::now();
    let results = index.search(&queries.vectors, &params);
    let search_s = search_started.elapsed().as_secs_f64();

    let mut provenance = Provenance::new(
        "liploc-localize",
        env!("CARGO_PKG_VERSION"),
        serde_json::json!({
            "k": params.k,
            "similarity": a.similarity.name(),
            "sequence_length": params.sequence_length,
            "sequence_speeds": params.sequence_speeds,
            "weights": a.weights,
            "batch": batch,
            "camera_prep": prep,
            "index": a.index.name(),
            "method": spec.kind.name(),
            "index_choice": why,
            "nlist": a.ivf.nlist,
            "nprobe": a.ivf.nprobe,
            "reduce": a.ivf.reduce,
            "rerank": a.ivf.rerank,
            "target_agreement": a.ivf.target_agreement,
            "half": a.ivf.half,
            "measured": index.measured(),
        }),
    );
    provenance.inputs.push(InputHash {
        path: a.map.display().to_string(),
        blake3: hash_file(&a.map)?,
    });
    provenance.inputs.push(InputHash {
        path: a.checkpoint.join(&a.weights).display().to_string(),
        blake3: ck.weights_hash.clone(),
    });
    provenance.inputs.extend(queries.inputs.iter().cloned());
    let record = LocalizationRecord {
        format: LOCALIZATION_FORMAT.to_string(),
        checkpoint: a.checkpoint.clone(),
        checkpoint_hash: ck.weights_hash.clone(),
        map: a.map.clone(),
        map_entries: map.len(),
        map_drives: map.drives.clone(),
        queries_from: if a.frames.is_some() {
            "frames"
        } else if a.bag.is_some() {
            "bag"
        } else {
            "images"
        }
        .into(),
        query_count: queries.len(),
        ground_axes: map.ground_axes,
        timing_s: Timing {
            open: open_s,
            embed: embed_s,
            search: search_s,
        },
        provenance,
        summary: None,
    };

    // Everything goes into a fresh directory beside --out, moved into place whole.
    let summary = liploc_io::atomic::write_dir(&a.out, |tmp| {
        write_outputs(tmp, &map, &queries, &results, record)
    })?;
    if !a.quiet.quiet {
        let truth = match summary.median_error_m {
            Some(m) => format!(
                ", {} of {} within 20 m (median error {:.1} m)",
                summary.within_20m, summary.with_ground_truth, m
            ),
            None => String::new(),
        };
        eprintln!(
            "wrote {}: {} queries in a map of {} entries ({} drives){truth}; map opened in {:.2} s, embedding {:.2} s, search {:.3} s, {:.1} s in all",
            a.out.display(),
            queries.len(),
            map.len(),
            map.drives.len(),
            open_s,
            embed_s,
            search_s,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

liploc_cli::stage_main!("liploc-localize", Args, run);
