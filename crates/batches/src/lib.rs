//! Training data: frames MCAP files -> batches of model inputs, built on worker threads
//! and handed over through a bounded queue, so the device never waits on decoding or
//! augmentation. Frames are held decoded in memory up to a cache budget; beyond it they
//! are read by frame number through the MCAP index.

mod partners;

use liploc_checkpoint::CrossDrive;
use liploc_core::frames::{Frame, FramesReader};
use liploc_core::rng::{hash, Rng};
use liploc_core::{Error, Result};
use liploc_model::transforms::{camera_input, lidar_input, mirror_rows, InputConfig};
use partners::{headings, names_sequence, partners, Place};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// One frame of the training set: which file, which frame, and (when cached) its data.
pub struct Sample {
    pub file: usize,
    pub frame: u64,
    pub position: Option<[f64; 3]>,
    /// The drive's direction of travel on the ground plane (unit vector), where it moves.
    pub heading: Option<[f64; 2]>,
}

/// All frames of the training (or validation) files.
pub struct FrameSet {
    pub readers: Vec<FramesReader>,
    pub samples: Vec<Sample>,
    /// The ground-plane axes of the positions (of the first file; training refuses a mix).
    pub ground_axes: [usize; 2],
    /// Per sample, the samples of other drives at the same place (see
    /// [`FrameSet::pair_across_drives`]); empty until asked for.
    pub partners: Vec<Vec<usize>>,
    cache: Vec<Option<Arc<Frame>>>,
}

impl FrameSet {
    /// Open `paths`; decode up to `cache_mb` of frames into memory.
    pub fn open(paths: &[PathBuf], cache_mb: usize) -> Result<Self> {
        let readers: Vec<FramesReader> = paths
            .iter()
            .map(|p| FramesReader::open(p))
            .collect::<Result<_>>()?;
        let mut samples = Vec::new();
        let mut cache = Vec::new();
        let mut budget = cache_mb as u64 * 1024 * 1024;
        for (fi, r) in readers.iter().enumerate() {
            let first = samples.len();
            for frame in r.iter() {
                let frame = frame?;
                let bytes = (frame.camera.data.len() + frame.range.range_m.len() * 4) as u64;
                samples.push(Sample {
                    file: fi,
                    frame: frame.index,
                    position: frame.pose.map(|p| p.translation()),
                    heading: None,
                });
                if bytes <= budget {
                    budget -= bytes;
                    cache.push(Some(Arc::new(frame)));
                } else {
                    cache.push(None);
                }
            }
            let drive = &mut samples[first..];
            let positions: Vec<_> = drive.iter().map(|s| s.position).collect();
            for (s, h) in drive
                .iter_mut()
                .zip(headings(&positions, r.meta().ground_axes))
            {
                s.heading = h;
            }
        }
        let ground_axes = readers.first().map_or([0, 2], |r| r.meta().ground_axes);
        Ok(FrameSet {
            readers,
            samples,
            ground_axes,
            partners: Vec::new(),
            cache,
        })
    }

    /// Find each sample's partners for cross-drive pairs: samples of another file of the
    /// same shared world (files named by sequence in `cross.worlds`) within
    /// `cross.radius_m` on the ground plane, heading within `cross.max_heading_deg`.
    /// Returns how many samples have one. Refuses a named sequence that no file holds, and
    /// a world whose files disagree on what their poses are (`pose_frame`).
    pub fn pair_across_drives(&mut self, cross: &CrossDrive) -> Result<usize> {
        let mut world_of = vec![None; self.readers.len()];
        for (w, world) in cross.worlds.iter().enumerate() {
            let mut pose_frame: Option<(&str, &std::path::Path)> = None;
            for seq in world {
                let files: Vec<usize> = (0..self.readers.len())
                    .filter(|&f| names_sequence(seq, &self.readers[f].meta().sequence))
                    .collect();
                if files.is_empty() {
                    return Err(Error::Usage(format!(
                        "--shared-world names sequence {seq}, which no training file holds"
                    )));
                }
                for f in files {
                    let (meta, path) = (self.readers[f].meta(), self.readers[f].path());
                    match pose_frame {
                        Some((frame, first)) if frame != meta.pose_frame => {
                            return Err(Error::invalid(
                                path,
                                format!(
                                    "its poses are '{}', those of {} '{frame}': one shared world needs one world frame",
                                    meta.pose_frame,
                                    first.display()
                                ),
                            ))
                        }
                        _ => pose_frame = Some((&meta.pose_frame, path)),
                    }
                    world_of[f] = Some(w);
                }
            }
        }
        let places: Vec<Place> = self
            .samples
            .iter()
            .map(|s| Place {
                world: world_of[s.file],
                file: s.file,
                position: s.position,
                heading: s.heading,
            })
            .collect();
        self.partners = partners(
            &places,
            self.ground_axes,
            cross.radius_m,
            cross.max_heading_deg,
        );
        Ok(self.partners.iter().filter(|p| !p.is_empty()).count())
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn frame(&self, i: usize) -> Result<Arc<Frame>> {
        match &self.cache[i] {
            Some(f) => Ok(f.clone()),
            None => Ok(Arc::new(
                self.readers[self.samples[i].file].frame(self.samples[i].frame)?,
            )),
        }
    }

    /// Divide into two sets (train, validation) at sample `positions`, sharing the decoded
    /// frames rather than decoding the files again.
    pub fn split(self, a: &[usize], b: &[usize]) -> Result<(FrameSet, FrameSet)> {
        let reopened = self
            .readers
            .iter()
            .map(|r| FramesReader::open(r.path()))
            .collect::<Result<Vec<_>>>()?;
        let ground_axes = self.ground_axes;
        let mut slots: Vec<Option<(Sample, Option<Arc<Frame>>)>> =
            self.samples.into_iter().zip(self.cache).map(Some).collect();
        let mut take = |positions: &[usize], readers: Vec<FramesReader>| {
            let (mut samples, mut cache) = (Vec::new(), Vec::new());
            for &p in positions {
                let (s, c) = slots[p].take().expect("positions are distinct");
                samples.push(s);
                cache.push(c);
            }
            FrameSet {
                readers,
                samples,
                ground_axes,
                partners: Vec::new(),
                cache,
            }
        };
        let first = take(a, self.readers);
        let second = take(b, reopened);
        Ok((first, second))
    }
}

/// A batch ready for the device: [n, 3, h, w] planar inputs.
pub struct Batch {
    pub n: usize,
    pub camera: Vec<f32>,
    pub lidar: Vec<f32>,
    /// Extra inputs of one negative per anchor (triplet loss only).
    pub negative_camera: Option<Vec<f32>>,
    pub negative_lidar: Option<Vec<f32>>,
    pub positions: Vec<Option<[f64; 3]>>,
    /// Multi-positive InfoNCE's [n, n] 0/1 mask (see [`positive_mask`]), when asked for.
    pub positives: Option<Vec<f32>>,
}

#[derive(Clone)]
pub struct BatchSpec {
    pub camera_size: [usize; 2],
    pub lidar_size: [usize; 2],
    pub input: InputConfig,
    pub augment: bool,
    pub negatives: bool,
    /// Build [`Batch::positives`] with this radius (m).
    pub positive_radius_m: Option<f64>,
    /// The share of pairs whose scan comes from a partner ([`FrameSet::partners`]).
    pub cross_drive_share: f32,
    pub seed: u64,
    pub epoch: usize,
}

/// Which slots of every batch a data-parallel replica builds: part `index` of `count`
/// equal parts, in slot order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole batch (one replica).
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    fn slots(self, n: usize) -> std::ops::Range<usize> {
        let part = n / self.count;
        self.index * part..(self.index + 1) * part
    }
}

/// Build one batch from sample positions `members` of `set`.
pub fn make_batch(
    set: &FrameSet,
    members: &[usize],
    spec: &BatchSpec,
    batch_no: usize,
) -> Result<Batch> {
    make_shard(set, members, spec, batch_no, Shard::WHOLE)
}

/// Build `shard`'s slots of the batch of `members`: each slot as the whole batch would
/// hold it (its augmentation is drawn for its slot, not its replica), and the positives'
/// mask of the whole batch (the loss sees every replica's rows).
pub fn make_shard(
    set: &FrameSet,
    members: &[usize],
    spec: &BatchSpec,
    batch_no: usize,
    shard: Shard,
) -> Result<Batch> {
    let slots = shard.slots(members.len());
    let mut b = Batch {
        n: slots.len(),
        camera: Vec::new(),
        lidar: Vec::new(),
        negative_camera: spec.negatives.then(Vec::new),
        negative_lidar: spec.negatives.then(Vec::new),
        positions: Vec::new(),
        positives: spec
            .positive_radius_m
            .map(|r| positive_mask(set, members, r)),
    };
    for k in slots {
        let i = members[k];
        let frame = set.frame(i)?;
        // Augmentation randomness depends on (seed, epoch, batch, slot) only.
        let mut rng = Rng::from_parts(&[spec.seed, spec.epoch as u64, batch_no as u64, k as u64]);
        let r = spec.augment.then_some(&mut rng);
        let mut camera = camera_input(&frame.camera, spec.camera_size, &spec.input, r);
        let scan = match cross_drive_partner(set, spec, i, batch_no, k) {
            Some(j) => set.frame(j)?,
            None => frame.clone(),
        };
        let r = spec.augment.then_some(&mut rng);
        let mut lidar = lidar_input(&scan.range, spec.lidar_size, &spec.input, r);
        if spec.augment && mirrored(spec, batch_no, k) {
            mirror_rows(&mut camera, spec.camera_size[1]);
            mirror_rows(&mut lidar, spec.lidar_size[1]);
        }
        b.camera.extend(camera);
        b.lidar.extend(lidar);
        b.positions.push(set.samples[i].position);
        if spec.negatives {
            let j = negative_for(
                set,
                i,
                &[spec.seed, spec.epoch as u64, batch_no as u64, k as u64],
            );
            let neg = set.frame(j)?;
            let r = spec.augment.then_some(&mut rng);
            b.negative_camera
                .as_mut()
                .expect("negatives")
                .extend(camera_input(&neg.camera, spec.camera_size, &spec.input, r));
            let r = spec.augment.then_some(&mut rng);
            b.negative_lidar
                .as_mut()
                .expect("negatives")
                .extend(lidar_input(&neg.range, spec.lidar_size, &spec.input, r));
        }
    }
    Ok(b)
}

/// Whether slot `k` of batch `batch_no` is mirrored (both inputs, [`InputConfig::mirror`]).
/// A stream of its own, so that runs without mirroring draw what they drew before.
fn mirrored(spec: &BatchSpec, batch_no: usize, k: usize) -> bool {
    const MIRROR_STREAM: u64 = 0x6d69_7272_6f72;
    spec.input.mirror > 0.0
        && Rng::from_parts(&[
            spec.seed,
            spec.epoch as u64,
            batch_no as u64,
            k as u64,
            MIRROR_STREAM,
        ])
        .chance(spec.input.mirror as f64)
}

/// The partner whose scan slot `k` of batch `batch_no` (sample `i`) takes, if it takes one:
/// with probability [`BatchSpec::cross_drive_share`], one of the sample's partners drawn at
/// random. A stream of its own, as [`mirrored`].
fn cross_drive_partner(
    set: &FrameSet,
    spec: &BatchSpec,
    i: usize,
    batch_no: usize,
    k: usize,
) -> Option<usize> {
    const CROSS_STREAM: u64 = 0x0063_726f_7373;
    let partners = set.partners.get(i).filter(|p| !p.is_empty())?;
    if !spec.augment || spec.cross_drive_share <= 0.0 {
        return None;
    }
    let mut rng = Rng::from_parts(&[
        spec.seed,
        spec.epoch as u64,
        batch_no as u64,
        k as u64,
        CROSS_STREAM,
    ]);
    rng.chance(spec.cross_drive_share as f64)
        .then(|| partners[rng.below(partners.len())])
}

/// The batch's positive pairs as an [n, n] 0/1 mask (row-major): each frame with itself,
/// and two frames of the same frames file whose positions lie within `radius` m on the
/// ground plane. Frames of different files are never positives: files need not share a
/// world frame (KITTI odometry poses start at each sequence's origin), and frames without
/// a pose are positives of themselves only.
pub fn positive_mask(set: &FrameSet, members: &[usize], radius: f64) -> Vec<f32> {
    let places: Vec<(usize, Option<[f64; 3]>)> = members
        .iter()
        .map(|&i| (set.samples[i].file, set.samples[i].position))
        .collect();
    mask_of_places(&places, set.ground_axes, radius)
}

/// [`positive_mask`] of (file, position) per batch member.
fn mask_of_places(
    places: &[(usize, Option<[f64; 3]>)],
    [a, b]: [usize; 2],
    radius: f64,
) -> Vec<f32> {
    let n = places.len();
    let mut mask = vec![0f32; n * n];
    for (r, (fi, pi)) in places.iter().enumerate() {
        for (c, (fj, pj)) in places.iter().enumerate() {
            let near = match (pi, pj) {
                (Some(p), Some(q)) if fi == fj => {
                    ((p[a] - q[a]).powi(2) + (p[b] - q[b]).powi(2)).sqrt() <= radius
                }
                _ => false,
            };
            if r == c || near {
                mask[r * n + c] = 1.0;
            }
        }
    }
    mask
}

/// Triplet negatives lie farther than this from the anchor (the evaluation threshold), so
/// that a drive that comes back to a place never pairs it with itself.
pub const NEGATIVE_MIN_DISTANCE_M: f64 = 20.0;

/// The negative for anchor `i`, drawn from `key`: a frame farther than
/// [`NEGATIVE_MIN_DISTANCE_M`] on the ground plane when the anchor has a pose (a few random
/// draws, then the first such frame after one); without poses, a frame a few positions
/// away in the drive.
pub fn negative_for(set: &FrameSet, i: usize, key: &[u64]) -> usize {
    let n = set.len();
    let draw = |salt: u64| {
        let mut parts = key.to_vec();
        parts.push(salt);
        hash(&parts) as usize
    };
    let [a, b] = set.ground_axes;
    if let Some(p) = set.samples[i].position {
        let far = |j: usize| {
            set.samples[j].position.is_some_and(|q| {
                ((p[a] - q[a]).powi(2) + (p[b] - q[b]).powi(2)).sqrt() > NEGATIVE_MIN_DISTANCE_M
            })
        };
        for t in 0..16 {
            let j = draw(100 + t) % n;
            if far(j) {
                return j;
            }
        }
        let start = draw(99) % n;
        if let Some(j) = (0..n).map(|d| (start + d) % n).find(|&j| far(j)) {
            return j;
        }
    }
    let gap = (n / 10).clamp(1, 50);
    let offset = gap + draw(7) % (n - 2 * gap).max(1);
    (i + offset) % n
}

/// The epoch's order: a permutation from (seed, epoch), cut into full batches (the
/// last partial batch is dropped, as contrastive batches need N > 1).
pub fn epoch_batches(n: usize, batch: usize, seed: u64, epoch: usize) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..n).collect();
    shuffle(
        &mut order,
        &mut Rng::from_parts(&[seed, epoch as u64, 0x0de2]),
    );
    order.chunks_exact(batch).map(|c| c.to_vec()).collect()
}

/// The epoch's order with each batch drawn from `drives` files (`file_of` gives each
/// sample's file): every file's samples are shuffled and cut into groups of
/// `batch / drives`, the groups are shuffled, and each run of `drives` groups is a batch.
/// The negatives of a frame are then mostly other places of its own drive, the hard ones
/// a map of that drive holds. A file's leftover samples (fewer than a group) and leftover
/// groups wait for another epoch's cut.
pub fn epoch_batches_by_drive(
    file_of: &[usize],
    batch: usize,
    drives: usize,
    seed: u64,
    epoch: usize,
) -> Vec<Vec<usize>> {
    let group = batch / drives;
    let files = file_of.iter().max().map_or(0, |m| m + 1);
    let mut rng = Rng::from_parts(&[seed, epoch as u64, 0xd71e]);
    let mut groups = Vec::new();
    for f in 0..files {
        let mut members: Vec<usize> = (0..file_of.len()).filter(|&i| file_of[i] == f).collect();
        shuffle(&mut members, &mut rng);
        groups.extend(members.chunks_exact(group).map(|c| c.to_vec()));
    }
    shuffle(&mut groups, &mut rng);
    groups.chunks_exact(drives).map(|g| g.concat()).collect()
}

fn shuffle<T>(items: &mut [T], rng: &mut Rng) {
    for i in (1..items.len()).rev() {
        items.swap(i, rng.below(i + 1));
    }
}

/// Batches built by `workers` threads, delivered in order through a queue of `prefetch`.
pub fn prefetch(
    set: Arc<FrameSet>,
    batches: Vec<Vec<usize>>,
    spec: BatchSpec,
    workers: usize,
    prefetch: usize,
    shard: Shard,
) -> impl Iterator<Item = Result<Batch>> {
    let workers = workers.max(1);
    let (tx, rx) = sync_channel::<(usize, Result<Batch>)>(prefetch.max(1));
    let batches = Arc::new(batches);
    for w in 0..workers {
        let (tx, set, batches, spec) = (tx.clone(), set.clone(), batches.clone(), spec.clone());
        std::thread::spawn(move || {
            for b in (w..batches.len()).step_by(workers) {
                let result = make_shard(&set, &batches[b], &spec, b, shard);
                if tx.send((b, result)).is_err() {
                    return; // the consumer stopped
                }
            }
        });
    }
    InOrder {
        rx,
        next: 0,
        total: batches.len(),
        pending: BTreeMap::new(),
    }
}

struct InOrder {
    rx: Receiver<(usize, Result<Batch>)>,
    next: usize,
    total: usize,
    pending: BTreeMap<usize, Result<Batch>>,
}

impl Iterator for InOrder {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Result<Batch>> {
        if self.next >= self.total {
            return None;
        }
        loop {
            if let Some(b) = self.pending.remove(&self.next) {
                self.next += 1;
                return Some(b);
            }
            match self.rx.recv() {
                Ok((i, b)) => {
                    self.pending.insert(i, b);
                }
                Err(_) => return Some(Err(Error::Failed("data loader workers stopped".into()))),
            }
        }
    }
}

/// Validation split as the release: a random 20 % of the frames, seed 42.
pub fn release_split(n: usize, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = Rng::new(seed);
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let n_val = ((n as f64) * fraction).round() as usize;
    let mut val = order[..n_val].to_vec();
    let mut train = order[n_val..].to_vec();
    val.sort_unstable();
    train.sort_unstable();
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::{epoch_batches_by_drive, mask_of_places};

    #[test]
    fn batches_by_drive_hold_equal_groups_of_single_files() {
        // Three files of 10, 7 and 5 samples, interleaved; batches of 6 from 2 files.
        let by_file = |i: usize| match i {
            0..=9 => 0,
            10..=16 => 1,
            _ => 2,
        };
        let file_of: Vec<usize> = (0..22).map(|i| by_file(i * 5 % 22)).collect();
        let batches = epoch_batches_by_drive(&file_of, 6, 2, 7, 0);
        // Groups of 3: 3 + 2 + 1 of the three files, paired into 3 batches.
        assert_eq!(batches.len(), 3);
        let mut seen = std::collections::HashSet::new();
        for b in &batches {
            assert_eq!(b.len(), 6);
            for g in b.chunks(3) {
                assert!(g.iter().all(|&i| file_of[i] == file_of[g[0]]), "{b:?}");
            }
            assert!(b.iter().all(|&i| seen.insert(i)), "a sample twice: {b:?}");
        }
        // Another epoch, another cut; the same epoch, the same one.
        assert_ne!(batches, epoch_batches_by_drive(&file_of, 6, 2, 7, 1));
        assert_eq!(batches, epoch_batches_by_drive(&file_of, 6, 2, 7, 0));
    }

    #[test]
    fn positives_are_near_frames_of_one_file() {
        // Ground axes x and z (KITTI's camera frame): y is height and must not count.
        let places = [
            (0, Some([0.0, 0.0, 0.0])),
            (0, Some([3.0, 100.0, 4.0])), // 5 m from the first on the ground
            (0, Some([6.0, 0.0, 8.0])),   // 10 m from the first, 5 m from the second
            (1, Some([0.0, 0.0, 0.0])),   // another file: never a positive of file 0
            (0, None),                    // no pose: itself only
        ];
        let m = mask_of_places(&places, [0, 2], 5.0);
        #[rustfmt::skip]
        let want = [
            1., 1., 0., 0., 0.,
            1., 1., 1., 0., 0.,
            0., 1., 1., 0., 0.,
            0., 0., 0., 1., 0.,
            0., 0., 0., 0., 1.,
        ];
        assert_eq!(m, want);
        // Radius 0: the diagonal, plain InfoNCE.
        let m = mask_of_places(&places, [0, 2], 0.0);
        let eye: Vec<f32> = (0..25)
            .map(|k| if k % 6 == 0 { 1.0 } else { 0.0 })
            .collect();
        assert_eq!(m, eye);
    }
}
