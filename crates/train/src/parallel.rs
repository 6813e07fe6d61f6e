//! Data-parallel training on burn's collective operations (`burn-collective`): one model
//! replica per device, each on its shard of every batch, so that N replicas with batches
//! of B / N train like one device with a batch of B.
//!
//! - The contrastive loss sees the whole batch: each replica gathers every replica's
//!   embeddings (an all-reduce of its own rows in an otherwise zero [B, D] tensor, exact
//!   since x + 0 = x) and computes the loss over all B x B pairs, its own rows tracked for
//!   backward. Its gradient is then the whole loss's gradient through its own samples, so
//!   the sum of the replicas' gradients (all-reduced) is the one-device gradient.
//!   Parameters that the loss uses directly (the temperature) get the whole batch's
//!   gradient on every replica and are not summed.
//! - Terms that are means over samples (triplet, range prediction) are taken over the
//!   replica's own samples and weighted by its share of the batch.
//! - Every step starts with the replicas agreeing whether any of them failed to read its
//!   shard or was asked to stop, and every epoch ends with the writing replica (rank 0)
//!   passing on its validation loss and whether it saved the epoch: so all stop together,
//!   follow one learning-rate schedule, and none waits forever on one that has gone.
//!
//! Replicas in one process are threads (`--devices`); across machines, one process per
//! node, meeting at an orchestrator that node 0 runs (`--nodes`, see docs/cluster.md; held
//! back by [`Layout::check`] until burn-collective's node sync is fixed).

use burn::collective::{
    self, AllReduceStrategy, CollectiveConfig, CollectiveError, PeerId, ReduceOperation,
};
use burn::module::{AutodiffModule, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData, TensorPrimitive};
use liploc_core::{Error, Result};
use liploc_model::weights::{load_from, named_tensors, TensorSource};
use liploc_model::LipLoc;

/// The environment variable that lets a run across nodes start (see [`Layout::check`]).
pub const ALLOW_NODES: &str = "LIPLOC_ALLOW_NODES";

/// The nodes of a run across machines: how many, which one this process is, and where
/// they meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Nodes {
    pub count: usize,
    pub rank: usize,
    /// `HOST:PORT` of node 0's orchestrator.
    pub coordinator: String,
    /// This node's host name or address as the other nodes reach it.
    pub host: String,
    /// The port this node serves its tensors on to the other nodes.
    pub port: u16,
}

/// How a run's replicas are laid out: `local` devices in every process, on one node or
/// on `nodes`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub local: usize,
    pub nodes: Option<Nodes>,
}

impl Layout {
    /// One replica on one device: no collective at all.
    pub fn single() -> Self {
        Layout {
            local: 1,
            nodes: None,
        }
    }

    pub fn world(&self) -> usize {
        self.local * self.nodes.as_ref().map_or(1, |n| n.count)
    }

    pub fn node_rank(&self) -> usize {
        self.nodes.as_ref().map_or(0, |n| n.rank)
    }

    /// The rank of this process's `k`-th device among all replicas.
    pub fn rank(&self, k: usize) -> usize {
        self.node_rank() * self.local + k
    }

    /// Refuses a run across nodes unless [`ALLOW_NODES`] is set: burn-collective 0.21.0
    /// completes one all-reduce between nodes and then waits forever (its node sync
    /// never forgets the nodes of the last one), so such a run would hang, not train.
    pub fn check(&self) -> Result<()> {
        if self.nodes.is_some() && std::env::var_os(ALLOW_NODES).is_none() {
            return Err(Error::Usage(format!(
                "training across nodes is held back: burn-collective 0.21.0's all-reduce between \
                 nodes returns once and then hangs (see docs/cluster.md); train on one node with \
                 --devices, or set {ALLOW_NODES}=1 to try it with a fixed burn"
            )));
        }
        Ok(())
    }

    fn config(&self) -> Result<CollectiveConfig> {
        let config = CollectiveConfig::default()
            .with_num_devices(self.local)
            .with_local_all_reduce_strategy(AllReduceStrategy::Centralized);
        let Some(n) = &self.nodes else {
            return Ok(config);
        };
        let address = |host_port: &str| {
            format!("ws://{host_port}")
                .parse()
                .map_err(|e: String| Error::Usage(format!("address {host_port}: {e}")))
        };
        Ok(config
            .with_num_nodes(n.count as u32)
            .with_global_address(address(&n.coordinator)?)
            .with_node_address(address(&format!("{}:{}", n.host, n.port))?)
            .with_data_service_port(n.port)
            .with_global_all_reduce_strategy(AllReduceStrategy::Tree(2)))
    }
}

/// Starts the orchestrator the nodes meet at, on `port` of this machine, in a thread of
/// its own that lives as long as the process.
pub fn start_orchestrator(port: u16) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::Failed(format!("the orchestrator's runtime: {e}")))?;
    std::thread::Builder::new()
        .name("liploc-orchestrator".into())
        .spawn(move || runtime.block_on(collective::start_global_orchestrator(port)))
        .map_err(|e| Error::Failed(format!("the orchestrator's thread: {e}")))?;
    Ok(())
}

/// One replica's handle on the collective. A run on one device is a world of one
/// ([`Peer::solo`]), whose collective operations are identities, so the training loop
/// has one path for any number of replicas.
///
/// Dropped, it leaves the collective; dropped by a panicking replica of a larger world, it
/// takes the process with it (abort, after the panic's message), since the others wait in
/// the collective for it and would wait forever.
pub struct Peer {
    pub rank: usize,
    pub world: usize,
    /// `None` in a world of one.
    id: Option<PeerId>,
    /// Leaves the collective of the backend the peer joined on.
    leave: fn(PeerId),
}

fn failed(what: &str, e: CollectiveError) -> Error {
    let why = match e {
        CollectiveError::LocalServerMissing => "the process's collective server is gone".into(),
        CollectiveError::InvalidConfig => "the node settings are incomplete".into(),
        other => format!("{other:?}"),
    };
    Error::Usage(format!("data-parallel {what}: {why}"))
}

impl Peer {
    /// The one replica of a run on one device.
    pub fn solo() -> Peer {
        Peer {
            rank: 0,
            world: 1,
            id: None,
            leave: |_| {},
        }
    }

    /// Registers replica `k` of this process on `device`; returns once every replica of
    /// the run (all nodes) has registered. burn-collective keeps one server per backend
    /// and process, so a process runs one data-parallel training at a time. A layout of
    /// one replica registers nothing: its peer is [`Peer::solo`].
    pub fn join<B: AutodiffBackend>(layout: &Layout, k: usize, device: &B::Device) -> Result<Peer> {
        if layout.world() == 1 {
            return Ok(Peer::solo());
        }
        let rank = layout.rank(k);
        let id = PeerId::from(rank as u32);
        collective::register::<B::InnerBackend>(id, device.clone(), layout.config()?)
            .map_err(|e| failed("register", e))?;
        Ok(Peer {
            rank,
            world: layout.world(),
            id: Some(id),
            leave: |id| {
                let _ = collective::finish_collective::<B::InnerBackend>(id);
            },
        })
    }

    fn sum<B: Backend, const D: usize>(&self, t: Tensor<B, D>) -> Result<Tensor<B, D>> {
        let Some(id) = self.id else {
            return Ok(t);
        };
        let summed =
            collective::all_reduce::<B>(id, t.into_primitive().tensor(), ReduceOperation::Sum)
                .map_err(|e| failed("all-reduce", e))?;
        Ok(Tensor::from_primitive(TensorPrimitive::Float(summed)))
    }

    /// The element-wise sums of every replica's `values` (the same length on each).
    pub fn agree<B: AutodiffBackend>(
        &self,
        values: &[f32],
        device: &B::Device,
    ) -> Result<Vec<f32>> {
        if self.id.is_none() {
            return Ok(values.to_vec());
        }
        let t = Tensor::<B::InnerBackend, 1>::from_data(TensorData::from(values), device);
        let summed = self.sum(t)?.into_data().convert::<f32>();
        Ok(summed.to_vec::<f32>().expect("float data"))
    }

    /// Every replica's rows of `local` ([n, D], tracked), stacked in rank order as
    /// [n x world, D]: this replica's rows as they came (so backward reaches them), the
    /// others' as constants.
    pub fn gather<B: AutodiffBackend>(&self, local: Tensor<B, 2>) -> Result<Tensor<B, 2>> {
        if self.id.is_none() {
            return Ok(local);
        }
        let [n, d] = local.dims();
        let (start, total) = (self.rank * n, self.world * n);
        let own = local.clone().inner();
        let padded = Tensor::<B::InnerBackend, 2>::zeros([total, d], &own.device())
            .slice_assign([start..start + n, 0..d], own);
        let all = Tensor::<B, 2>::from_inner(self.sum(padded)?);
        let mut parts = Vec::with_capacity(3);
        if start > 0 {
            parts.push(all.clone().slice([0..start, 0..d]));
        }
        parts.push(local);
        if start + n < total {
            parts.push(all.slice([start + n..total, 0..d]));
        }
        Ok(Tensor::cat(parts, 0))
    }

    /// The sum of every replica's gradients of `model`'s parameters in `g`: one
    /// all-reduce of them all laid end to end (in the modules' order, the same on every
    /// replica), not one per parameter.
    pub fn sum_gradients<B: AutodiffBackend, M: AutodiffModule<B>>(
        &self,
        model: &M,
        mut g: GradientsParams,
    ) -> Result<GradientsParams> {
        if self.id.is_none() {
            return Ok(g);
        }
        let mut flat = Flatten::<B> {
            grads: &mut g,
            parts: vec![],
            lengths: vec![],
        };
        model.visit(&mut flat);
        let Flatten { parts, lengths, .. } = flat;
        if parts.is_empty() {
            return Ok(g);
        }
        let summed = self.sum(Tensor::cat(parts, 0))?;
        model.visit(&mut Unflatten::<B> {
            grads: &mut g,
            summed,
            lengths: lengths.into_iter(),
            at: 0,
        });
        Ok(g)
    }

    /// `model` with rank 0's weights (BatchNorm statistics included), so that replicas
    /// built apart (processes on other nodes) start as one.
    pub fn same_weights<B: AutodiffBackend>(&self, model: LipLoc<B>) -> Result<LipLoc<B>> {
        if self.id.is_none() {
            return Ok(model);
        }
        let (mut named, _) = named_tensors::<B, _>(&model);
        let device = model.logit_scale.device();
        // BTreeMap order: the same tensors in the same order on every replica.
        for t in named.values_mut() {
            let values = if self.rank == 0 {
                TensorData::new(t.data.clone(), [t.data.len()])
            } else {
                TensorData::zeros::<f32, _>([t.data.len()])
            };
            let summed = self.sum(Tensor::<B::InnerBackend, 1>::from_data(values, &device))?;
            t.data = summed
                .into_data()
                .convert::<f32>()
                .to_vec()
                .expect("float data");
        }
        let (model, report) = load_from(model, &TensorSource::from_named(&named), "", "");
        assert!(report.is_complete(), "a model's own weights fit it");
        Ok(model)
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let Some(id) = self.id else {
            return;
        };
        if std::thread::panicking() {
            std::process::abort();
        }
        (self.leave)(id);
    }
}

/// Takes the gradients of a module's parameters out of `grads`, flattened, in visiting
/// order (a parameter without one is skipped).
struct Flatten<'a, B: AutodiffBackend> {
    grads: &'a mut GradientsParams,
    parts: Vec<Tensor<B::InnerBackend, 1>>,
    lengths: Vec<(ParamId, usize)>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for Flatten<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(g) = self.grads.remove::<B::InnerBackend, D>(param.id) {
            let flat: Tensor<B::InnerBackend, 1> = g.flatten(0, D - 1);
            self.lengths.push((param.id, flat.dims()[0]));
            self.parts.push(flat);
        }
    }
}

/// Puts the summed gradients back, each its parameter's shape, in the same order.
struct Unflatten<'a, B: AutodiffBackend> {
    grads: &'a mut GradientsParams,
    summed: Tensor<B::InnerBackend, 1>,
    lengths: std::vec::IntoIter<(ParamId, usize)>,
    at: usize,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for Unflatten<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let next = self.lengths.as_slice().first().map(|(id, n)| (*id, *n));
        let Some((id, n)) = next.filter(|(id, _)| *id == param.id) else {
            return;
        };
        self.lengths.next();
        let part = self.summed.clone().slice(self.at..self.at + n);
        self.at += n;
        let shape: [usize; D] = param.val().dims();
        self.grads
            .register::<B::InnerBackend, D>(id, part.reshape(shape));
    }
}
