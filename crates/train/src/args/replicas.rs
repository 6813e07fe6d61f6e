//! The flags of data-parallel training: the devices of this process (`--devices`) and
//! the nodes of a run across machines (`--nodes`, `--node-rank`, `--coordinator`, or
//! `--slurm` to read them from Slurm's environment).

use liploc_cli::{usage, Device};
use liploc_train::{Layout, Nodes};

#[derive(clap::Args, Debug, Clone, Default)]
pub struct ReplicaArgs {
    /// Data-parallel training, one replica per device, each on batch-size / replicas of
    /// every batch, negatives gathered from all (e.g. cuda:0,cuda:1; cpu,cpu for CPU
    /// workers). Replaces --device.
    #[arg(long, value_delimiter = ',', num_args = 1.., value_name = "DEVICE,...", conflicts_with = "device")]
    pub devices: Vec<Device>,
    /// Nodes (machines) of a data-parallel run, each with the same --devices.
    #[arg(long, value_name = "N")]
    pub nodes: Option<usize>,
    /// This node's number, 0 to nodes - 1; node 0 writes the run directory and runs the
    /// orchestrator the others meet at.
    #[arg(long, value_name = "R")]
    pub node_rank: Option<usize>,
    /// HOST:PORT of node 0's orchestrator (the same on every node).
    #[arg(long, value_name = "HOST:PORT")]
    pub coordinator: Option<String>,
    /// This node's host name or address as the others reach it [default: the host name].
    #[arg(long, value_name = "HOST")]
    pub node_address: Option<String>,
    /// The port this node serves tensors on to the others [default: the coordinator's
    /// port + 1 + node rank].
    #[arg(long, value_name = "PORT")]
    pub node_port: Option<u16>,
    /// Take --nodes, --node-rank and --node-address from Slurm (SLURM_NNODES, SLURM_NODEID,
    /// SLURMD_NODENAME) and --coordinator from LIPLOC_COORDINATOR, where not given.
    #[arg(long)]
    pub slurm: bool,
}

impl ReplicaArgs {
    /// This process's devices: --devices, else the one --device.
    pub fn devices(&self, device: Device) -> anyhow::Result<Vec<Device>> {
        let devices = match self.devices.is_empty() {
            true => vec![device],
            false => self.devices.clone(),
        };
        let cuda = devices.iter().filter(|d| d.cuda_index().is_some()).count();
        if cuda != 0 && cuda != devices.len() {
            return Err(usage("--devices: either all cpu or all cuda:N, not both"));
        }
        let mut indices: Vec<_> = devices.iter().filter_map(|d| d.cuda_index()).collect();
        indices.sort_unstable();
        if indices.windows(2).any(|w| w[0] == w[1]) {
            return Err(usage("--devices: a CUDA device is named twice"));
        }
        Ok(devices)
    }

    /// The run's layout for `local` devices in each process; `env` reads the environment.
    pub fn layout(
        &self,
        local: usize,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> anyhow::Result<Layout> {
        let from_slurm = |name: &str| self.slurm.then(|| env(name)).flatten();
        let number =
            |flag: &str, given: Option<usize>, var: &str| -> anyhow::Result<Option<usize>> {
                match (given, from_slurm(var)) {
                    (Some(n), _) => Ok(Some(n)),
                    (None, Some(v)) => v
                        .trim()
                        .parse()
                        .map(Some)
                        .map_err(|_| usage(format!("{flag}: {var}={v} is not a number"))),
                    (None, None) => Ok(None),
                }
            };
        let count = number("--nodes", self.nodes, "SLURM_NNODES")?.unwrap_or(1);
        if count <= 1 {
            return Ok(Layout { local, nodes: None });
        }
        let rank = number("--node-rank", self.node_rank, "SLURM_NODEID")?
            .ok_or_else(|| usage("--nodes N needs --node-rank R (or --slurm in a Slurm job)"))?;
        if rank >= count {
            return Err(usage(format!(
                "--node-rank {rank}: the ranks of {count} nodes are 0 to {}",
                count - 1
            )));
        }
        let coordinator = self
            .coordinator
            .clone()
            .or_else(|| from_slurm("LIPLOC_COORDINATOR"))
            .ok_or_else(|| {
                usage("--nodes N needs --coordinator HOST:PORT (node 0's address and a free port)")
            })?;
        let port = coordinator_port(&coordinator)?;
        let host = match self
            .node_address
            .clone()
            .or_else(|| from_slurm("SLURMD_NODENAME"))
        {
            Some(h) => h,
            None => host_name()?,
        };
        let port_default = port.checked_add(1 + rank as u16);
        let node_port = self
            .node_port
            .or(port_default)
            .ok_or_else(|| usage("--node-port: the coordinator's port leaves no room above it"))?;
        Ok(Layout {
            local,
            nodes: Some(Nodes {
                count,
                rank,
                coordinator,
                host,
                port: node_port,
            }),
        })
    }
}

/// The PORT of `HOST:PORT`.
pub fn coordinator_port(coordinator: &str) -> anyhow::Result<u16> {
    coordinator
        .rsplit_once(':')
        .and_then(|(host, port)| (!host.is_empty()).then_some(port))
        .and_then(|p| p.parse().ok())
        .ok_or_else(|| usage(format!("--coordinator {coordinator}: expected HOST:PORT")))
}

fn host_name() -> anyhow::Result<String> {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    match name.trim() {
        "" => Err(usage(
            "--nodes: this machine's host name is unknown; give --node-address",
        )),
        n => Ok(n.to_string()),
    }
}
