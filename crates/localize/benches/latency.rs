//! Per-query latency of liploc-localize in a 10,000-entry map, embedding included: one
//! image at a time, and a batch of 64, split into PNG decode, the resize to the frames'
//! camera size, embedding (input transform and camera encoder) and search (exact, and
//! fused over 10 frames). The demo's model (resnet_nano, camera 160x64) and the paper's
//! (ViT-S at 224x224), on a KITTI-sized image (1241x376), untrained weights (the cost
//! does not depend on them). `cargo bench -p liploc-localize --bench latency`.

use liploc_checkpoint::{load_checkpoint, BEST_WEIGHTS};
use liploc_core::map::{Map, MapDrive};
use liploc_core::provenance::Provenance;
use liploc_core::Pose;
use liploc_localize::{read_image, CameraPrep, MapIndex, SearchParams};
use liploc_model::CpuBackend as B;
use liploc_resize::CameraResize;
use liploc_search::Similarity;
use std::time::Instant;

const MAP_ENTRIES: usize = 10_000;

fn random_map(dim: usize) -> Map {
    let mut s = 7u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    let vectors: Vec<f32> = (0..MAP_ENTRIES * dim).map(|_| next()).collect();
    Map {
        dim,
        vectors,
        frames: (0..MAP_ENTRIES as i64).collect(),
        drive_of: vec![0; MAP_ENTRIES],
        poses: (0..MAP_ENTRIES)
            .map(|i| {
                Some(Pose::from_translation_quaternion(
                    [i as f64, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                ))
            })
            .collect(),
        drives: vec![MapDrive {
            dataset: "bench".into(),
            sequence: "0".into(),
            frames_blake3: String::new(),
        }],
        checkpoint_hash: String::new(),
        model: serde_json::Value::Null,
        normalized: true,
        ground_axes: [0, 1],
        provenance: Provenance::new("bench", "0", serde_json::json!({})),
    }
}

/// Median of `reps` runs of `f`, in seconds.
fn median(reps: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

/// One model: its latency table rows.
fn bench_model(arch: &str, input: [usize; 2], rule: CameraResize, reps: usize) {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("f.mcap");
    liploc_testkit::frames_file(&frames, 4, 1, true);
    let mut cfg = liploc_testkit::tiny_config();
    cfg.model = liploc_model::ModelConfig::new(arch).unwrap();
    cfg.model.camera_input = input;
    cfg.model.lidar_input = [32, 160];
    let run = dir.path().join("run");
    liploc_testkit::untrained_run(&cfg, &[frames], &run);
    let device = Default::default();
    let ck = load_checkpoint::<B>(&run, BEST_WEIGHTS, &device).unwrap();
    let map = random_map(cfg.model.projection_dim);
    // The frames' camera size is the model input here (as in the demo and the paper).
    let prep = CameraPrep {
        width: input[1] as u32,
        height: input[0] as u32,
        rule,
    };
    let png = dir.path().join("query.png");
    image::RgbImage::from_fn(1241, 376, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
    })
    .save(&png)
    .unwrap();
    println!(
        "{arch}, camera input {}x{} ({rule:?} resize from 1241x376 PNG), {MAP_ENTRIES}-entry map of {}-d, {} threads",
        input[1],
        input[0],
        map.dim,
        rayon::current_num_threads()
    );
    let index = MapIndex::new(&map, Similarity::Cosine);
    for batch in [1usize, 64] {
        let decode = median(5, || {
            for _ in 0..batch {
                std::hint::black_box(read_image(&png).unwrap());
            }
        });
        let full = read_image(&png).unwrap();
        let resize = median(5, || {
            for _ in 0..batch {
                std::hint::black_box(prep.apply(&full));
            }
        });
        let img = prep.apply(&full);
        let images: Vec<_> = (0..batch).map(|_| &img).collect();
        std::hint::black_box(ck.encode_cameras(&images, &device)); // warm-up
        let embed = median(reps, || {
            std::hint::black_box(ck.encode_cameras(&images, &device));
        });
        let queries = ck.encode_cameras(&images, &device);
        let params = |length| SearchParams {
            sequence_length: length,
            ..SearchParams::top(5)
        };
        let search = median(51, || {
            std::hint::black_box(index.search(&queries, &params(1)));
        });
        let fused = median(21, || {
            std::hint::black_box(index.search(&queries, &params(10)));
        });
        let per = |t: f64| 1e3 * t / batch as f64;
        println!(
            "  batch {batch:>2}: {:8.2} ms/query = decode {:5.2} + resize {:5.2} + embed {:7.2} + search {:5.3} ms \
             (search {:.1} % of embedding; fused over 10: {:.3} ms/query)",
            per(decode + resize + embed + search),
            per(decode),
            per(resize),
            per(embed),
            per(search),
            100.0 * search / embed,
            per(fused)
        );
    }
}

fn main() {
    // The kernels' setup, as the stage binaries make it.
    liploc_kernels::setup();
    println!("liploc-localize latency per query, embedding included");
    bench_model("resnet_nano", [64, 160], CameraResize::Antialias, 5);
    bench_model(
        "vit_small_patch16_224",
        [224, 224],
        CameraResize::Release,
        3,
    );
}
