//! A small pipeline (synthetic world, frames, run, embeddings, top-K, report, export, map,
//! localization) made with the stage binaries, and the command of each stage.

use anyhow::{bail, Context, Result};
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Where the binaries are and where the pipeline's files go.
pub struct Pipeline {
    pub bin: PathBuf,
    pub work: PathBuf,
}

/// One stage's command and the output it makes.
#[derive(Clone)]
pub struct StageRun {
    pub stage: &'static str,
    pub program: PathBuf,
    pub args: Vec<OsString>,
    /// The final output path (file or directory).
    pub output: PathBuf,
}

impl StageRun {
    pub fn command(&self) -> Command {
        let mut c = Command::new(&self.program);
        c.args(&self.args);
        c
    }

    /// Run to the end; an error names the stage and its stderr.
    pub fn run(&self) -> Result<()> {
        let o = self
            .command()
            .output()
            .with_context(|| format!("starting {}", self.program.display()))?;
        if !o.status.success() {
            bail!(
                "{} failed ({}): {}",
                self.stage,
                o.status,
                String::from_utf8_lossy(&o.stderr)
            );
        }
        Ok(())
    }

    /// The same command writing to another output path (for reference runs).
    pub fn with_output(&self, output: &Path) -> StageRun {
        let mut s = self.clone();
        for a in &mut s.args {
            if Path::new(a.as_os_str()) == self.output {
                *a = output.as_os_str().to_owned();
            }
        }
        s.output = output.to_path_buf();
        s
    }
}

/// The tiny model every training run of the fault suite uses.
pub const TINY_TRAINING: [&str; 9] = [
    "--model",
    "vit_nano",
    "--camera-input-size",
    "32x16",
    "--lidar-input-size",
    "40x8",
    "--batch",
    "8",
    "-q",
];

pub(crate) fn args(list: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<OsString> {
    list.iter().map(|a| a.as_ref().to_owned()).collect()
}

/// The stage binaries the pipeline runs (each the name of its workspace crate).
pub const STAGE_BINARIES: [&str; 8] = [
    "liploc-synth",
    "liploc-preprocess",
    "liploc-train",
    "liploc-embed",
    "liploc-retrieve",
    "liploc-evaluate",
    "liploc-export",
    "liploc-localize",
];

impl Pipeline {
    pub fn new(bin: &Path, work: &Path) -> Result<Self> {
        for b in STAGE_BINARIES {
            if !bin.join(b).is_file() {
                bail!(
                    "{} not found: build the binaries first",
                    bin.join(b).display()
                );
            }
        }
        std::fs::create_dir_all(work)?;
        Ok(Pipeline {
            bin: bin.to_path_buf(),
            work: work.to_path_buf(),
        })
    }

    pub fn exe(&self, name: &str) -> PathBuf {
        self.bin.join(name)
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.work.join(name)
    }

    /// The stages in order; each reads what the ones before it wrote.
    pub fn stages(&self) -> Vec<StageRun> {
        let p = |n: &str| self.path(n);
        vec![
            StageRun {
                stage: "synth",
                program: self.exe("liploc-synth"),
                args: args(&[
                    &"--out",
                    &p("synth"),
                    &"--layout",
                    &"kitti360",
                    &"--sequences",
                    &"0,1",
                    &"--frame-count",
                    &"40",
                    &"--town",
                    &"7",
                    &"--blocks",
                    &"3",
                    &"--image-scale",
                    &"0.25",
                    &"--azimuth-steps",
                    &"1000",
                    &"--threads",
                    &"2",
                    &"-q",
                ]),
                output: p("synth"),
            },
            StageRun {
                stage: "preprocess",
                program: self.exe("liploc-preprocess"),
                args: args(&[
                    &"--dataset",
                    &"kitti360",
                    &"--root",
                    &p("synth"),
                    &"--sequence",
                    &"0",
                    &"--camera-size",
                    &"64x32",
                    &"--out",
                    &p("f0.mcap"),
                    &"-q",
                ]),
                output: p("f0.mcap"),
            },
            StageRun {
                stage: "preprocess",
                program: self.exe("liploc-preprocess"),
                args: args(&[
                    &"--dataset",
                    &"kitti360",
                    &"--root",
                    &p("synth"),
                    &"--sequence",
                    &"1",
                    &"--camera-size",
                    &"64x32",
                    &"--out",
                    &p("f1.mcap"),
                    &"-q",
                ]),
                output: p("f1.mcap"),
            },
            StageRun {
                stage: "train",
                program: self.exe("liploc-train"),
                args: args(&[
                    &"--frames",
                    &p("f0.mcap"),
                    &"--out",
                    &p("run"),
                    &"--epochs",
                    &"3",
                    &"--workers",
                    &"1",
                ])
                .into_iter()
                .chain(TINY_TRAINING.iter().map(OsString::from))
                .collect(),
                output: p("run"),
            },
            StageRun {
                stage: "embed",
                program: self.exe("liploc-embed"),
                args: args(&[
                    &"--checkpoint",
                    &p("run"),
                    &"--frames",
                    &p("f1.mcap"),
                    &"--modality",
                    &"camera",
                    &"--out",
                    &p("q.emb.safetensors"),
                    &"-q",
                ]),
                output: p("q.emb.safetensors"),
            },
            StageRun {
                stage: "embed",
                program: self.exe("liploc-embed"),
                args: args(&[
                    &"--checkpoint",
                    &p("run"),
                    &"--frames",
                    &p("f0.mcap"),
                    &"--modality",
                    &"lidar",
                    &"--out",
                    &p("d.emb.safetensors"),
                    &"-q",
                ]),
                output: p("d.emb.safetensors"),
            },
            StageRun {
                stage: "retrieve",
                program: self.exe("liploc-retrieve"),
                args: args(&[
                    &"--query",
                    &p("q.emb.safetensors"),
                    &"--database",
                    &p("d.emb.safetensors"),
                    &"--k",
                    &"5",
                    &"--out",
                    &p("t.topk.safetensors"),
                    &"-q",
                ]),
                output: p("t.topk.safetensors"),
            },
            StageRun {
                stage: "evaluate",
                program: self.exe("liploc-evaluate"),
                args: args(&[
                    &"--topk",
                    &p("t.topk.safetensors"),
                    &"--query",
                    &p("q.emb.safetensors"),
                    &"--database",
                    &p("d.emb.safetensors"),
                    &"--query-frames",
                    &p("f1.mcap"),
                    &"--database-frames",
                    &p("f0.mcap"),
                    &"--out",
                    &p("report"),
                    &"-q",
                ]),
                output: p("report"),
            },
            StageRun {
                stage: "export",
                program: self.exe("liploc-export"),
                args: args(&[&p("run"), &"--out", &p("best.safetensors")]),
                output: p("best.safetensors"),
            },
            StageRun {
                stage: "embed-map",
                program: self.exe("liploc-embed"),
                args: args(&[
                    &"map",
                    &"--checkpoint",
                    &p("run"),
                    &"--frames",
                    &p("f0.mcap"),
                    &"--out",
                    &p("town.map.safetensors"),
                    &"-q",
                ]),
                output: p("town.map.safetensors"),
            },
            StageRun {
                stage: "localize",
                program: self.exe("liploc-localize"),
                args: args(&[
                    &"--checkpoint",
                    &p("run"),
                    &"--map",
                    &p("town.map.safetensors"),
                    &"--frames",
                    &p("f1.mcap"),
                    &"--sequence-length",
                    &"3",
                    &"--out",
                    &p("loc"),
                    &"-q",
                ]),
                output: p("loc"),
            },
            // A robot's recording: a synthetic drive as a ROS 2 bag, and its frames.
            StageRun {
                stage: "synth (rosbag)",
                program: self.exe("liploc-synth"),
                args: args(&[
                    &"--out",
                    &p("bags"),
                    &"--layout",
                    &"rosbag",
                    &"--sequences",
                    &"drive",
                    &"--frame-count",
                    &"20",
                    &"--town",
                    &"7",
                    &"--blocks",
                    &"3",
                    &"--image-scale",
                    &"0.25",
                    &"--azimuth-steps",
                    &"1000",
                    &"-q",
                ]),
                output: p("bags"),
            },
            StageRun {
                stage: "preprocess (rosbag)",
                program: self.exe("liploc-preprocess"),
                args: args(&[
                    &"--dataset",
                    &"rosbag",
                    &"--bag",
                    &p("bags").join("drive.mcap"),
                    &"--pose-topic",
                    &"/tf",
                    &"--camera-size",
                    &"64x32",
                    &"--out",
                    &p("bag-frames.mcap"),
                    &"-q",
                ]),
                output: p("bag-frames.mcap"),
            },
        ]
    }

    /// Make every stage's output once, in order (skipping what exists).
    pub fn build(&self) -> Result<()> {
        for s in self.stages() {
            if !s.output.exists() {
                s.run()?;
            }
        }
        Ok(())
    }
}
