//! Cross-drive partners: which frames of other drives of one shared world show the same
//! place, heading the same way (see `FrameSet::pair_across_drives`).

/// Whether `given` (as `--shared-world` takes it) names the frames file's `sequence`: the
/// name itself, or a number that KITTI-360's `2013_05_28_drive_0010_sync` or KITTI's
/// `08` carries (`10`, `8`), as `liploc-preprocess --sequence` takes them.
pub fn names_sequence(given: &str, sequence: &str) -> bool {
    let number = |s: &str| -> Option<u64> {
        let digits = match s.split_once("drive_") {
            Some((_, rest)) => rest.split('_').next()?,
            None => s,
        };
        digits.parse().ok()
    };
    given == sequence || matches!((number(given), number(sequence)), (Some(a), Some(b)) if a == b)
}

/// Each frame's direction of travel on the ground plane (`axes` of the positions of one
/// drive, in drive order): the unit vector from two frames before to two frames after
/// (clamped at the ends); none where the drive moves less than 0.1 m over that span (a
/// stop: no direction to tell) or a pose is missing.
pub fn headings(positions: &[Option<[f64; 3]>], [a, b]: [usize; 2]) -> Vec<Option<[f64; 2]>> {
    let n = positions.len();
    (0..n)
        .map(|k| {
            let (p, q) = (
                positions[k.saturating_sub(2)]?,
                positions[(k + 2).min(n - 1)]?,
            );
            let (dx, dy) = (q[a] - p[a], q[b] - p[b]);
            let len = dx.hypot(dy);
            (len >= 0.1).then(|| [dx / len, dy / len])
        })
        .collect()
}

/// What [`partners`] knows of a sample.
pub struct Place {
    /// Index of the shared world the sample's file belongs to, if any.
    pub world: Option<usize>,
    pub file: usize,
    pub position: Option<[f64; 3]>,
    pub heading: Option<[f64; 2]>,
}

/// For each place, the places of other files of its world within `radius` m on the
/// ground plane whose headings differ by at most `max_heading_deg` (ascending). Places are
/// bucketed on a grid of `radius` cells, so the cost grows with the frames, not their
/// square.
pub fn partners(
    places: &[Place],
    [a, b]: [usize; 2],
    radius: f64,
    max_heading_deg: f64,
) -> Vec<Vec<usize>> {
    let cos_max = max_heading_deg.to_radians().cos();
    let cell = |p: &[f64; 3]| {
        (
            (p[a] / radius).floor() as i64,
            (p[b] / radius).floor() as i64,
        )
    };
    let mut grid: std::collections::HashMap<(usize, i64, i64), Vec<usize>> = Default::default();
    for (i, pl) in places.iter().enumerate() {
        if let (Some(w), Some(p), Some(_)) = (pl.world, pl.position, pl.heading) {
            let (x, y) = cell(&p);
            grid.entry((w, x, y)).or_default().push(i);
        }
    }
    places
        .iter()
        .map(|pl| {
            let (Some(w), Some(p), Some(h)) = (pl.world, pl.position, pl.heading) else {
                return Vec::new();
            };
            let (x, y) = cell(&p);
            let mut near: Vec<usize> = (-1..=1)
                .flat_map(|dx| (-1..=1).map(move |dy| (w, x + dx, y + dy)))
                .filter_map(|key| grid.get(&key))
                .flatten()
                .copied()
                .filter(|&j| {
                    let o = &places[j];
                    let (q, g) = (o.position.expect("gridded"), o.heading.expect("gridded"));
                    o.file != pl.file
                        && (p[a] - q[a]).hypot(p[b] - q[b]) <= radius
                        && h[0] * g[0] + h[1] * g[1] >= cos_max
                })
                .collect();
            near.sort_unstable();
            near
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_worlds_name_sequences_as_preprocess_does() {
        assert!(names_sequence("10", "2013_05_28_drive_0010_sync"));
        assert!(names_sequence(
            "2013_05_28_drive_0010_sync",
            "2013_05_28_drive_0010_sync"
        ));
        assert!(names_sequence("0010", "10"));
        assert!(names_sequence("8", "08"));
        assert!(!names_sequence("1", "2013_05_28_drive_0010_sync"));
        assert!(!names_sequence("10", "2013_05_28_drive_0100_sync"));
        assert!(!names_sequence("town", "08"));
    }

    #[test]
    fn headings_follow_the_drive_and_stops_have_none() {
        // Ground axes x, z: north along z for three frames, a stop, then east along x.
        let p = |x: f64, z: f64| Some([x, 7.0, z]);
        let positions = [
            p(0.0, 0.0),
            p(0.0, 1.0),
            p(0.0, 2.0),
            p(0.0, 2.0),
            p(0.0, 2.0),
            p(0.0, 2.0),
            p(0.0, 2.0),
            p(2.0, 2.0),
            None,
        ];
        let h = headings(&positions, [0, 2]);
        assert_eq!(h[0], Some([0.0, 1.0])); // frames 0 -> 2
        assert_eq!(h[1], Some([0.0, 1.0])); // 0 -> 3
        assert_eq!(h[2], Some([0.0, 1.0])); // 0 -> 4
        assert_eq!(h[4], None); // 2 -> 6: standing still
        assert_eq!(h[3], Some([0.0, 1.0])); // 1 -> 5: 1 m north
        assert_eq!(h[5], Some([1.0, 0.0])); // 3 -> 7
        assert_eq!(h[6], None); // 4 -> 8: no pose at 8
    }

    #[test]
    fn partners_are_near_same_way_frames_of_other_drives_of_one_world() {
        let place = |world, file, x: f64, z: f64, h: [f64; 2]| Place {
            world,
            file,
            position: Some([x, 0.0, z]),
            heading: Some(h),
        };
        let (north, south) = ([0.0, 1.0], [0.0, -1.0]);
        let turned = [30.5f64.to_radians().sin(), 30.5f64.to_radians().cos()];
        let places = [
            place(Some(0), 0, 0.0, 0.0, north),   // 0
            place(Some(0), 0, 0.0, 1.0, north),   // 1: same drive: never a partner of 0
            place(Some(0), 1, 1.5, 0.5, north),   // 2: 1.58 m away: a partner of 0 and 1
            place(Some(0), 1, 1.5, 3.5, north),   // 3: 2.92 m from 1, 3.81 from 0
            place(Some(0), 2, 0.0, 0.0, south),   // 4: the other way round
            place(Some(0), 2, -1.0, 0.0, turned), // 5: 30.5 degrees off
            place(Some(1), 3, 0.0, 0.0, north),   // 6: another world at the same coordinates
            place(None, 4, 0.0, 0.0, north),      // 7: in no shared world
            Place {
                world: Some(0),
                file: 3,
                position: Some([0.0, 0.0, 0.0]),
                heading: None, // 8: a stop
            },
        ];
        let got = partners(&places, [0, 2], 3.0, 30.0);
        let want: Vec<Vec<usize>> = vec![
            vec![2],
            vec![2, 3],
            vec![0, 1],
            vec![1],
            vec![],
            vec![],
            vec![],
            vec![],
            vec![],
        ];
        assert_eq!(got, want);
        // A wider angle takes the turned frame (and only it) as well.
        assert_eq!(partners(&places, [0, 2], 3.0, 31.0)[0], vec![2, 5]);
    }
}
