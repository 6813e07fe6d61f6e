//! The equirectangular mappings against OpenCV (byte for byte), against the release's
//! formula in NumPy, and against closed forms on hand-made fisheye images.

use liploc_fisheye::{
    calibrated_map, kitti360_like_image_02, release_map, remap_linear_u8, side_by_side, PairMapper,
    SampleMap, RELEASE_SIZE,
};
use serde_json::Value;
use std::f64::consts::PI;

fn fixture() -> Value {
    serde_json::from_str(include_str!("opencv_remap.json")).unwrap()
}

fn bytes(v: &Value) -> Vec<u8> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u8)
        .collect()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn case_map(case: &Value) -> SampleMap {
    SampleMap {
        width: case["width"].as_u64().unwrap() as u32,
        height: case["height"].as_u64().unwrap() as u32,
        x: floats(&case["map_x"]),
        y: floats(&case["map_y"]),
    }
}

#[test]
fn remap_matches_opencv_byte_for_byte() {
    let f = fixture();
    let (w, h) = (
        f["width"].as_u64().unwrap() as u32,
        f["height"].as_u64().unwrap() as u32,
    );
    let img = bytes(&f["image"]);
    for case in f["cases"].as_array().unwrap() {
        let ours = remap_linear_u8(&img, w, h, 3, &case_map(case));
        let theirs = bytes(&case["remap"]);
        let differing = ours.iter().zip(&theirs).filter(|(a, b)| a != b).count();
        assert_eq!(
            differing, 0,
            "case {}: {differing} bytes differ",
            case["name"]
        );
    }
}

#[test]
fn release_map_follows_the_release_formula_in_numpy() {
    let f = fixture();
    let case = &f["cases"][0];
    assert_eq!(case["name"], "release");
    let theirs = case_map(case);
    let ours = release_map(f["width"].as_u64().unwrap() as u32, 24);
    assert_eq!((ours.width, ours.height), (theirs.width, theirs.height));
    let worst = ours
        .x
        .iter()
        .zip(&theirs.x)
        .chain(ours.y.iter().zip(&theirs.y))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    // Both in f32 by the same steps; only the trigonometric functions' last bits differ.
    assert!(worst < 2e-5, "largest coordinate difference {worst} px");
}

/// An equidistant 180-degree fisheye image `n` x `n`: red is the angle off the optical axis
/// (0 at the centre, 255 at 90 degrees), green the direction around it.
fn radial_pattern(n: u32) -> Vec<u8> {
    let c = 0.5 * n as f64;
    let mut img = Vec::with_capacity((n * n * 3) as usize);
    for y in 0..n {
        for x in 0..n {
            let (dx, dy) = (x as f64 - c, y as f64 - c);
            let angle_off_axis = dx.hypot(dy) / n as f64 * PI; // equidistant: r = n angle / pi
            let around = dy.atan2(dx);
            img.push((255.0 * angle_off_axis / (PI / 2.0)).round().min(255.0) as u8);
            img.push((255.0 * (around + PI) / (2.0 * PI)).round() as u8);
            img.push(0);
        }
    }
    img
}

#[test]
fn release_mapping_of_a_radial_pattern_has_its_closed_form() {
    let n = 1400;
    let img = radial_pattern(n);
    let map = release_map(n, RELEASE_SIZE);
    assert_eq!((map.width, map.height), (1400, 1400));
    let out = remap_linear_u8(&img, n, n, 3, &map);
    let (mut checked, mut worst_r, mut worst_g) = (0, 0.0f64, 0.0f64);
    for v in (0..1400).step_by(7) {
        for u in (0..1400).step_by(7) {
            // The release's pixel-corner convention on the 2800-wide panorama, middle half.
            let lon = 2.0 * PI * ((u + 700) as f64 / 2800.0 - 0.5);
            let lat = PI * (v as f64 / 1400.0 - 0.5);
            let off_axis = (lat.cos() * lon.cos()).clamp(-1.0, 1.0).acos();
            let around = lat.sin().atan2(lat.cos() * lon.sin());
            if off_axis > 85f64.to_radians() || off_axis < 2f64.to_radians() {
                continue; // the image circle's rim and the singular centre
            }
            if (around.abs() - PI).abs() < 0.05 {
                continue; // green wraps from 255 to 0 there
            }
            let px = &out[(v * 1400 + u) * 3..][..3];
            worst_r = worst_r.max((px[0] as f64 - 255.0 * off_axis / (PI / 2.0)).abs());
            worst_g = worst_g.max((px[1] as f64 - 255.0 * (around + PI) / (2.0 * PI)).abs());
            checked += 1;
        }
    }
    assert!(checked > 30_000, "{checked}");
    assert!(
        worst_r <= 1.6 && worst_g <= 1.6,
        "worst {worst_r} / {worst_g} levels"
    );
}

#[test]
fn calibrated_mapping_undoes_the_mei_model() {
    // A fisheye image through the model: each pixel shows its ray's longitude (red) and
    // latitude (green) about the optical axis. Its equirectangular image must be two ramps.
    let cal = kitti360_like_image_02().scaled(0.5);
    let (w, h) = (cal.width, cal.height);
    let mut img = vec![0u8; (w * h * 3) as usize];
    for v in 0..h {
        for u in 0..w {
            if let Some(d) = cal.unproject(u as f64, v as f64) {
                let lon = d[0].atan2(d[2]);
                let lat = d[1].asin();
                let i = ((v * w + u) * 3) as usize;
                img[i] = (255.0 * (lon / PI + 0.5)).round().clamp(0.0, 255.0) as u8;
                img[i + 1] = (255.0 * (lat / PI + 0.5)).round().clamp(0.0, 255.0) as u8;
                img[i + 2] = 255;
            }
        }
    }
    let size = 300;
    let out = remap_linear_u8(&img, w, h, 3, &calibrated_map(&cal, size));
    let (mut checked, mut worst) = (0, 0.0f64);
    for v in 0..size {
        for u in 0..size {
            let px = &out[((v * size + u) * 3) as usize..][..3];
            let lon = PI * ((u as f64 + 0.5) / size as f64 - 0.5);
            let lat = PI * ((v as f64 + 0.5) / size as f64 - 0.5);
            if lon.abs() > 80f64.to_radians() || lat.abs() > 80f64.to_radians() || px[2] < 255 {
                continue;
            }
            let want = [255.0 * (lon / PI + 0.5), 255.0 * (lat / PI + 0.5)];
            worst = worst.max(
                (px[0] as f64 - want[0])
                    .abs()
                    .max((px[1] as f64 - want[1]).abs()),
            );
            checked += 1;
        }
    }
    assert!(checked > 60_000, "{checked}");
    assert!(worst <= 1.6, "worst {worst} levels");
}

#[test]
fn pair_puts_the_left_camera_first() {
    let n = 64;
    let red: Vec<u8> = (0..n * n).flat_map(|_| [200u8, 0, 0]).collect();
    let blue: Vec<u8> = (0..n * n).flat_map(|_| [0u8, 0, 200]).collect();
    let mapper = PairMapper::release(n, n);
    let (img, w, h) = mapper.pair((&red, n, n), (&blue, n, n));
    assert_eq!((w, h), (2800, 1400));
    let at = |x: usize, y: usize| &img[(y * 2800 + x) * 3..][..3];
    assert_eq!(at(700, 700), [200, 0, 0]);
    assert_eq!(at(2100, 700), [0, 0, 200]);
    let (joined, w, h) = side_by_side(&[1, 2, 3, 4, 5, 6], 1, &[7, 8, 9, 10, 11, 12], 1, 2);
    assert_eq!(
        (joined, w, h),
        (vec![1, 2, 3, 7, 8, 9, 4, 5, 6, 10, 11, 12], 2, 2)
    );
}
