//! The command-line conventions every liploc binary shares, in one place:
//!
//! - argument types with one spelling each: [`ImageSize`] (`WxH`), [`Shard`] (`I/N`),
//!   [`Device`] (`cpu`, `cuda`, `cuda:N`), and the flag groups [`ThreadsArg`] and
//!   [`QuietArg`] to flatten into a binary's arguments;
//! - [`one_of`]: the value parser of a closed set ([`Named`]), so `--help` lists it;
//! - [`progress_bar`]: the progress bar (drawn only on a terminal, never with `--quiet`);
//! - [`run_main`]: exit 0 on success, 1 for a runtime error (it names the file and frame),
//!   2 for a usage error ([`usage`] or [`liploc_core::Error::Usage`]; clap's own parse
//!   errors exit 2 too);
//! - [`assert_documented`]: every binary's test that each option has help text;
//! - [`keep_freed_memory`]: the allocator policy every stage's `main` sets first;
//! - [`stop`]: SIGTERM and SIGINT (a clean stop at once, or between training steps).

pub mod stop;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
pub use indicatif::ProgressBar;
use indicatif::{ProgressDrawTarget, ProgressStyle};
use liploc_core::names::{parse_named, Named};
use std::fmt;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::str::FromStr;

/// An image size, always written `WxH` (width first, as image tools write it): `224x224`,
/// `160x64`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    pub width: usize,
    pub height: usize,
}

impl ImageSize {
    /// `[height, width]`, the order of tensors and of liploc's model configs.
    pub fn hw(self) -> [usize; 2] {
        [self.height, self.width]
    }

    /// The old `HxW` spelling of `liploc-train --camera-input` / `--lidar-input`.
    pub fn parse_height_first(s: &str) -> Result<Self, String> {
        let wh: ImageSize = s.parse()?;
        Ok(ImageSize {
            width: wh.height,
            height: wh.width,
        })
    }
}

impl FromStr for ImageSize {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (w, h) = s
            .split_once('x')
            .ok_or_else(|| format!("'{s}': expected WxH, e.g. 224x224"))?;
        let width: usize = w.parse().map_err(|_| format!("bad width in '{s}'"))?;
        let height: usize = h.parse().map_err(|_| format!("bad height in '{s}'"))?;
        if width == 0 || height == 0 {
            return Err(format!("'{s}': width and height must be positive"));
        }
        Ok(ImageSize { width, height })
    }
}

impl fmt::Display for ImageSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// Shard `I/N`: the frames whose frame number mod N equals I.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    pub fn pair(self) -> (u32, u32) {
        (self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("'{s}': expected I/N, e.g. 0/4"))?;
        let index: u32 = i.parse().map_err(|_| format!("bad shard index in '{s}'"))?;
        let count: u32 = n.parse().map_err(|_| format!("bad shard count in '{s}'"))?;
        if count == 0 || index >= count {
            return Err(format!("shard '{s}': need 0 <= I < N"));
        }
        Ok(Shard { index, count })
    }
}

/// `--device`: where the model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Device {
    Cpu,
    Cuda(usize),
}

impl Device {
    /// The CUDA device's number, `None` for the CPU.
    pub fn cuda_index(self) -> Option<usize> {
        match self {
            Device::Cpu => None,
            Device::Cuda(index) => Some(index),
        }
    }
}

impl FromStr for Device {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse) {
                Some(Ok(n)) => Ok(Device::Cuda(n)),
                _ => Err(format!("unknown device '{s}' (cpu, cuda, cuda:N)")),
            },
        }
    }
}

/// `--threads N`: the size of the worker pool for per-frame work.
#[derive(clap::Args, Debug, Clone)]
pub struct ThreadsArg {
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..))]
    pub threads: Option<u16>,
}

impl ThreadsArg {
    /// Size the global rayon pool; call before any parallel work.
    pub fn apply(&self) -> anyhow::Result<()> {
        if let Some(n) = self.threads {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n.into())
                .build_global()?;
        }
        Ok(())
    }
}

/// `--sequence-length L --sequence-speeds V,...`: sequence fusion (liploc-retrieve,
/// liploc-localize; the rule is liploc-search's).
#[derive(clap::Args, Debug, Clone)]
pub struct SequenceArgs {
    /// Sequence fusion: score each map frame by the mean similarity of the L consecutive
    /// query frames ending at this query with map frames along a path ending there
    /// (queries and map in frame order per drive). 1 is the single-frame search.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub sequence_length: u32,
    /// Map frames per query frame along the path, comma-separated; the best speed counts.
    /// 1 is SeqSLAM's fixed diagonal (query and map drives at the same speed per frame).
    #[arg(long, value_delimiter = ',', default_value = "1", value_parser = positive_speed)]
    pub sequence_speeds: Vec<f32>,
}

fn agreement(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 1.0 => Ok(v),
        _ => Err(format!("'{s}' is not a share in (0, 1]")),
    }
}

fn positive_speed(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 16.0 => Ok(v),
        _ => Err(format!("'{s}' is not a speed ratio in (0, 16]")),
    }
}

/// `--index`: how liploc-retrieve and liploc-localize search.
pub use liploc_search::IndexKind as Index;

/// The approximate index's flags (liploc-retrieve, liploc-localize). What is not given is
/// chosen when the index is built: the cheapest setting whose top-1 agreement with exact
/// search, measured on a sample, meets --target-agreement.
#[derive(clap::Args, Debug, Clone)]
pub struct IvfArgs {
    /// Cells of the IVF index (0: about 4 sqrt(N)).
    #[arg(long, default_value_t = 0)]
    pub nlist: usize,
    /// Cells scanned per query: more is slower and closer to exact [default: chosen for
    /// the target when the index is built, and saved with it].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..).map(|v| v as usize))]
    pub nprobe: Option<usize>,
    /// Principal directions the cells are scanned in, the best candidates then ranked
    /// by the full vectors (0: scan the full vectors) [default: chosen for the target].
    #[arg(long)]
    pub reduce: Option<usize>,
    /// Candidates beyond --k that a reduced scan ranks again by the full vectors
    /// [default: chosen for the target].
    #[arg(long)]
    pub rerank: Option<usize>,
    /// The share of queries whose first result must equal the exact search's: the open
    /// settings are chosen to meet it, and a measured agreement below it is a warning.
    #[arg(long, default_value_t = liploc_search::DEFAULT_TARGET, value_parser = agreement)]
    pub target_agreement: f64,
    /// Store the IVF index's vectors as half floats (half the memory).
    #[arg(long)]
    pub half: bool,
    /// Save the IVF index here, or read it back (memory-mapped) when it indexes this
    /// database with these parameters.
    #[arg(long, value_name = "FILE")]
    pub index_file: Option<PathBuf>,
}

impl IvfArgs {
    pub fn params(&self) -> liploc_search::IvfParams {
        liploc_search::IvfParams {
            nlist: self.nlist,
            reduce: self.reduce,
            rerank: self.rerank,
            nprobe: self.nprobe,
            target: self.target_agreement,
            half: self.half,
            ..liploc_search::IvfParams::default()
        }
    }

    /// The index `--index` and these flags name, by `similarity`; an IVF index saved at
    /// `--index-file` (else `default_file`) must index the database `identity()` names.
    pub fn spec(
        &self,
        kind: Index,
        similarity: liploc_search::Similarity,
        default_file: Option<PathBuf>,
        identity: impl FnOnce() -> liploc_core::Result<String>,
    ) -> liploc_core::Result<liploc_search::IndexSpec> {
        let file = self.index_file.clone().or(default_file);
        let saved = match (kind, file) {
            (Index::Ivf | Index::Auto, Some(path)) => Some(liploc_search::SavedIndex {
                path,
                identity: identity()?,
            }),
            _ => None,
        };
        Ok(liploc_search::IndexSpec {
            kind,
            similarity,
            ivf: self.params(),
            saved,
        })
    }
}

/// `-q, --quiet`.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct QuietArg {
    /// No progress bar and no summary line (errors are still printed).
    #[arg(short, long)]
    pub quiet: bool,
}

/// The value parser of a closed set ([`Named`]): `--help` lists its names (each with its
/// line of help), clap refuses any other name.
pub fn one_of<T: Named>() -> impl TypedValueParser<Value = T> {
    let values = T::ALL
        .iter()
        .map(|v| PossibleValue::new(v.name()).help(v.help()));
    PossibleValuesParser::new(values).map(|s| parse_named::<T>(&s).expect("a listed name"))
}

/// A progress bar over `total` items (`None`: set later), with `template` after the
/// bar; hidden when quiet or when stderr is not a terminal (logs of batch jobs).
pub fn progress_bar(total: Option<u64>, quiet: bool, template: &str) -> ProgressBar {
    let bar = if quiet || !std::io::stderr().is_terminal() {
        ProgressBar::with_draw_target(total, ProgressDrawTarget::hidden())
    } else {
        ProgressBar::new(total.unwrap_or(0))
    };
    let style =
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar
}

/// An error in how a binary was called (bad combination of flags, a value out of range):
/// exit code 2.
#[derive(Debug)]
pub struct UsageError(pub String);

impl fmt::Display for UsageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// A usage error as an `anyhow::Error` (exit code 2).
/// Take `out`'s writer lock for `tool` (see `liploc_io::lock`), saying on stderr when
/// it was taken over from a process that died. Hold the result until the output is done.
pub fn lock_output(
    out: &std::path::Path,
    tool: &str,
) -> anyhow::Result<liploc_io::lock::OutputLock> {
    let lock = liploc_io::lock::OutputLock::acquire(out, tool)?;
    if let Some(warning) = lock.takeover_warning() {
        eprintln!("{tool}: warning: {warning}");
    }
    Ok(lock)
}

pub fn usage(message: impl Into<String>) -> anyhow::Error {
    UsageError(message.into()).into()
}

/// The exit code for an error: 2 for a usage error anywhere in its chain,
/// [`stop::PREEMPTED_EXIT`] for a run stopped by a signal where it can resume, else 1.
pub fn exit_code(e: &anyhow::Error) -> i32 {
    if e.chain().any(|c| {
        matches!(
            c.downcast_ref::<liploc_core::Error>(),
            Some(liploc_core::Error::Stopped(_))
        )
    }) {
        return stop::PREEMPTED_EXIT;
    }
    let is_usage = e.chain().any(|c| {
        c.downcast_ref::<UsageError>().is_some()
            || matches!(
                c.downcast_ref::<liploc_core::Error>(),
                Some(liploc_core::Error::Usage(_))
            )
    });
    if is_usage {
        2
    } else {
        1
    }
}

/// How a stage reports an error on stderr: `<name>: error: <message>`.
pub fn error_line(name: &str, message: &str) -> String {
    format!("{name}: error: {message}")
}

/// For the stages' tests: `output` is a runtime error (exit 1) whose first stderr line is
/// `message` as [`error_line`] prints it.
pub fn assert_error(output: &std::process::Output, name: &str, message: &str) {
    let err = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().next().unwrap_or(""), error_line(name, message));
}

/// Parse the arguments, run, and exit: 0, 1 (runtime error) or 2 (usage error), with the
/// error printed as `<name>: error: ...`.
pub fn run_main<A: clap::Parser>(name: &str, run: impl FnOnce(A) -> anyhow::Result<()>) -> ! {
    let args = A::parse();
    match run(args) {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            eprintln!("{}", error_line(name, &format!("{e:#}")));
            std::process::exit(exit_code(&e))
        }
    }
}

/// Keep freed memory in the process for reuse instead of returning it to the system
/// (glibc's malloc: every block up to 32 MiB from the heap, the heap never trimmed). A
/// training step allocates and frees the same tensors of tens of MiB every batch; by
/// default glibc maps each anew, and the kernel zeroes and faults in the fresh pages
/// (measured in docs/results/train-speed.md). Whether the policy was applied (only on glibc).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets allocator parameters; both values are in range.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

/// A stage binary's `main` (the allocator policy, then parse, run, exit through
/// [`run_main`]) and its test that every option has help text:
/// `liploc_cli::stage_main!("liploc-embed", Cli, run);`.
#[macro_export]
macro_rules! stage_main {
    ($name:literal, $args:ty, $run:expr) => {
        fn main() {
            // Every stage runs under the same allocator policy, set before anything allocates,
            // and stops cleanly on SIGTERM / SIGINT.
            $crate::keep_freed_memory();
            $crate::stop::install();
            $crate::run_main::<$args>($name, $run)
        }

        #[cfg(test)]
        #[test]
        fn every_option_has_help() {
            $crate::assert_parser_documented::<$args>();
        }
    };
}

/// [`assert_documented`] for a derived parser (each binary's `every_option_has_help` test).
pub fn assert_parser_documented<P: clap::CommandFactory>() {
    assert_documented(P::command());
}

/// Panics naming every option or positional argument of `cmd` (and of its subcommands)
/// that has no help text, after clap's own consistency checks.
pub fn assert_documented(cmd: clap::Command) {
    let mut cmd = cmd;
    cmd.build();
    let mut missing = Vec::new();
    collect_undocumented(&cmd, cmd.get_name(), &mut missing);
    assert!(missing.is_empty(), "options without help text: {missing:?}");
}

fn collect_undocumented(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
    for a in cmd.get_arguments() {
        if a.is_hide_set() || ["help", "version"].contains(&a.get_id().as_str()) {
            continue;
        }
        let text = a.get_help().map(|h| h.to_string()).unwrap_or_default();
        if text.trim().is_empty() {
            missing.push(format!("{path} {}", a.get_id()));
        }
    }
    for sub in cmd.get_subcommands() {
        if sub.get_name() == "help" {
            continue;
        }
        collect_undocumented(sub, &format!("{path} {}", sub.get_name()), missing);
    }
}

/// The CPU as benchmarks name it beside their figures: its model name and family, from
/// /proc/cpuinfo (`unknown CPU` where there is none).
pub fn cpu_name() -> String {
    cpu_name_in(&std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default())
}

fn cpu_name_in(cpuinfo: &str) -> String {
    let field = |name: &str| {
        cpuinfo
            .lines()
            .find(|l| l.split(':').next().is_some_and(|k| k.trim() == name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    match (field("model name"), field("cpu family")) {
        (Some(model), Some(family)) => format!("{model} (family {family})"),
        (Some(model), None) => model,
        _ => "unknown CPU".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn the_cpu_is_named_by_model_and_family() {
        let info = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC 7B13\n";
        assert_eq!(cpu_name_in(info), "AMD EPYC 7B13 (family 25)");
        assert_eq!(cpu_name_in("model name : Xeon\n"), "Xeon");
        assert_eq!(cpu_name_in(""), "unknown CPU");
    }

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_allocator_policy() {
        // mallopt refuses a mapping threshold above its maximum (32 MiB on 64-bit).
        assert!(keep_freed_memory());
    }

    #[test]
    fn image_sizes_are_width_first() {
        let s: ImageSize = "160x64".parse().unwrap();
        assert_eq!((s.width, s.height, s.hw()), (160, 64, [64, 160]));
        assert_eq!(s.to_string(), "160x64");
        assert_eq!(ImageSize::parse_height_first("64x160").unwrap(), s);
        for bad in ["160", "0x64", "ax64", "160x", "160x64x3"] {
            assert!(bad.parse::<ImageSize>().is_err(), "{bad}");
        }
    }

    #[test]
    fn shards_and_devices() {
        assert_eq!("1/4".parse::<Shard>().unwrap().pair(), (1, 4));
        for bad in ["4/4", "0/0", "1", "a/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
        assert_eq!("cpu".parse::<Device>(), Ok(Device::Cpu));
        assert_eq!("cuda".parse::<Device>(), Ok(Device::Cuda(0)));
        assert_eq!("cuda:3".parse::<Device>(), Ok(Device::Cuda(3)));
        assert!("cuda:x".parse::<Device>().is_err());
        assert!("tpu".parse::<Device>().is_err());
    }

    #[test]
    fn usage_errors_exit_2_and_others_1() {
        assert_eq!(exit_code(&usage("--k must be positive")), 2);
        let core_usage: anyhow::Error = liploc_core::Error::Usage("unknown sequence".into()).into();
        assert_eq!(exit_code(&core_usage.context("opening")), 2);
        let io: anyhow::Error = liploc_core::Error::invalid("a.mcap", "truncated").into();
        assert_eq!(exit_code(&io), 1);
        let stopped: anyhow::Error = liploc_core::Error::Stopped("epoch 3".into()).into();
        assert_eq!(
            exit_code(&stopped.context("training")),
            stop::PREEMPTED_EXIT
        );
    }

    #[derive(Parser)]
    struct Documented {
        /// A documented flag.
        #[arg(long)]
        size: Option<ImageSize>,
        #[command(flatten)]
        quiet: QuietArg,
    }

    #[derive(Parser)]
    struct Undocumented {
        #[arg(long)]
        bare: bool,
        /// Has help.
        #[arg(long, value_parser = one_of::<Light>())]
        light: Option<Light>,
    }

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Light {
        Morning,
        Evening,
    }

    liploc_core::named!(
        Light,
        "light",
        Morning => "morning": "sun in the east",
        Evening => "evening": "sun in the west",
    );

    #[test]
    fn finds_options_without_help() {
        use clap::CommandFactory;
        assert_documented(Documented::command());
        let r = std::panic::catch_unwind(|| assert_documented(Undocumented::command()));
        let message = *r.unwrap_err().downcast::<String>().unwrap();
        assert!(
            message.contains("bare") && !message.contains("light"),
            "{message}"
        );
    }

    #[test]
    fn one_of_lists_and_refuses() {
        use clap::CommandFactory;
        let help = Undocumented::command().render_long_help().to_string();
        assert!(
            help.contains("morning: sun in the east") && help.contains("evening"),
            "{help}"
        );
        assert!(Undocumented::try_parse_from(["x", "--light", "noon"]).is_err());
        let ok = Undocumented::try_parse_from(["x", "--light", "evening"]).unwrap();
        assert_eq!(ok.light, Some(Light::Evening));
    }
}
