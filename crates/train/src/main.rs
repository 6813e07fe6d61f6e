//! `liploc-train`: train the two encoders on frames MCAP files.

mod args;

use args::{request, Args, Request};
use liploc_cli::{progress_bar, Device, ProgressBar};
use liploc_model::device::{check_cuda, on_devices, DevicesTask};
use liploc_model::transforms::CameraNormalise;
use liploc_train::{
    train_parallel, EpochMetrics, InitWeights, Layout, Observer, Start, TrainConfig, TrainData,
};

struct Progress {
    bar: ProgressBar,
    quiet: bool,
    epochs: usize,
}

impl Observer for Progress {
    fn epoch_start(&mut self, epoch: usize, steps: usize) {
        self.bar.set_length(steps as u64);
        self.bar.set_position(0);
        self.bar
            .set_prefix(format!("epoch {}/{}", epoch + 1, self.epochs));
    }
    fn step(&mut self, loss: f64, pairs_per_s: f64) {
        self.bar
            .set_message(format!("loss {loss:.4}, {pairs_per_s:.1} pairs/s"));
        self.bar.inc(1);
    }
    fn epoch_end(&mut self, m: &EpochMetrics) {
        if !self.quiet {
            self.bar.suspend(|| {
                eprintln!(
                    "epoch {:>3}: train {:.4} val {:.4} | top-1 L->C {:.2} C->L {:.2} | cos cam {:.3} lidar {:.3} | scale {:.1}{} | lr {:.1e}/{:.1e}/{:.1e} | {:.1} pairs/s, {:.0} s",
                    m.epoch, m.train_loss, m.val_loss, m.top1_lidar_to_camera, m.top1_camera_to_lidar,
                    m.mean_cosine_camera, m.mean_cosine_lidar, m.logit_scale,
                    m.val_recall1_2d3d.map(|r| format!(" | val R@1 {r:.3}")).unwrap_or_default(),
                    m.lr_camera, m.lr_lidar, m.lr_head, m.pairs_per_s, m.seconds
                )
            });
        }
    }
    fn warn(&mut self, message: &str) {
        self.bar.suspend(|| eprintln!("warning: {message}"));
    }
    fn info(&mut self, message: &str) {
        if !self.quiet {
            self.bar.suspend(|| eprintln!("{message}"));
        }
    }
    fn should_stop(&mut self) -> bool {
        liploc_cli::stop::requested()
    }
}

fn run(a: Args) -> anyhow::Result<()> {
    let quiet = a.quiet.quiet;
    // The devices first: nothing is read or written for a device that is not there.
    let devices = a.replicas.devices(a.device)?;
    for d in &devices {
        if let Device::Cuda(index) = d {
            check_cuda(*index, "liploc-train").map_err(anyhow::Error::msg)?;
        }
    }
    let layout = a
        .replicas
        .layout(devices.len(), &|name| std::env::var(name).ok())?;
    layout.check()?;
    let Request {
        cfg,
        out,
        start,
        data,
        init,
    } = request(&a)?;
    let mut progress = Progress {
        bar: progress_bar(None, quiet, "{prefix} {bar:30} {pos}/{len} {msg}"),
        quiet,
        epochs: cfg.epochs,
    };
    if !quiet {
        let m = &cfg.model;
        let size = |hw: [usize; 2]| format!("{}x{}", hw[1], hw[0]);
        let mut extras = String::new();
        if let Some(n) = cfg.average_from {
            extras += &format!(", weights averaged from epoch {n}");
        }
        if cfg.weight_decay_encoders > 0.0 {
            extras += &format!(", encoder weight decay {}", cfg.weight_decay_encoders);
        }
        if cfg.input.camera_shadows > 0.0 {
            extras += &format!(
                ", cast shadows on {} of camera images",
                cfg.input.camera_shadows
            );
        }
        if cfg.input.camera_normalise == CameraNormalise::PerImage {
            extras += ", camera images standardised per image";
        }
        if let Some(c) = &cfg.cross_drive {
            extras += &format!(
                ", cross-drive pairs {} ({} shared worlds)",
                c.share,
                c.worlds.len()
            );
        }
        if layout.world() > 1 {
            extras += &format!(
                ", {} replicas of batch {} ({} per node{}), negatives gathered from all",
                layout.world(),
                cfg.batch_size / layout.world().max(1),
                layout.local,
                layout
                    .nodes
                    .as_ref()
                    .map(|n| format!(", node {} of {}", n.rank, n.count))
                    .unwrap_or_default()
            );
        }
        eprintln!(
            "liploc-train: {}; camera {} lidar {} (WxH), batch {}, {} epoch{}, lr {:.0e}/{:.0e}/{:.0e}{extras}",
            m.summary(), size(m.camera_input), size(m.lidar_input), cfg.batch_size, cfg.epochs,
            if cfg.epochs == 1 { "" } else { "s" }, cfg.lr_camera, cfg.lr_lidar, cfg.lr_head,
        );
    }
    // SIGTERM / SIGINT: finish the current step, keep the last complete epoch, exit 75.
    liploc_cli::stop::stop_between_steps();
    let started = std::time::Instant::now();
    // Node 0 runs the orchestrator every node registers with (itself included).
    if let Some(n) = layout.nodes.as_ref().filter(|n| n.rank == 0) {
        liploc_train::parallel::start_orchestrator(args::coordinator_port(&n.coordinator)?)?;
    }
    let cuda: Option<Vec<usize>> = devices.iter().map(|d| d.cuda_index()).collect();
    let history = on_devices(
        cuda.as_deref(),
        devices.len(),
        Train {
            layout: &layout,
            cfg: &cfg,
            data: &data,
            out: &out,
            init: &init,
            start,
            obs: &mut progress,
        },
    )?;
    progress.bar.finish_and_clear();
    if !quiet && layout.node_rank() > 0 {
        eprintln!(
            "liploc-train: node {} done in {:.1} s; node 0 wrote {}",
            layout.node_rank(),
            started.elapsed().as_secs_f64(),
            out.display()
        );
    } else if !quiet {
        let last = history.last();
        eprintln!(
            "wrote {}: {} epoch{}, last val loss {:.4}{}, {:.1} s",
            out.display(),
            history.len(),
            if history.len() == 1 { "" } else { "s" },
            last.map(|m| m.val_loss).unwrap_or(f64::NAN),
            last.and_then(|m| m.val_recall1_2d3d)
                .map(|r| format!(", val R@1 {r:.3}"))
                .unwrap_or_default(),
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

struct Train<'a> {
    layout: &'a Layout,
    cfg: &'a TrainConfig,
    data: &'a TrainData,
    out: &'a std::path::Path,
    init: &'a InitWeights,
    start: Start,
    obs: &'a mut dyn Observer,
}

impl DevicesTask for Train<'_> {
    type Output = liploc_core::Result<Vec<EpochMetrics>>;
    fn run<B: burn::tensor::backend::Backend>(self, devices: &[B::Device]) -> Self::Output {
        train_parallel::<burn::backend::Autodiff<B>>(
            self.cfg,
            self.data,
            self.out,
            self.init,
            self.start,
            devices,
            self.layout,
            self.obs,
        )
    }
}

liploc_cli::stage_main!("liploc-train", Args, run);
