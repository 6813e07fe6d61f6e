//! Bad inputs of `liploc-preprocess --dataset rosbag`: a synthetic drive's ROS 2 bag
//! truncated, topics that are not there or not named, a tf tree without the asked frame,
//! clocks too far apart to pair.

use super::fixtures::{tiny_world, truncate};
use super::{Case, Ctx};
use crate::pipeline::args as os;
use anyhow::Result;
use std::ffi::OsString;

pub(super) fn cases(cx: &Ctx) -> Result<Vec<Case>> {
    let pre = cx.p.exe("liploc-preprocess");
    let world = cx.dir.join("worldbag");
    tiny_world(&cx.p.exe("liploc-synth"), &world, "rosbag", "00")?;
    let bag = world.join("00.mcap");
    let mut cases = Vec::new();
    let mut case =
        |name: &str, code: i32, needles: &[&str], extra: &[&str], truncated: bool| -> Result<()> {
            let d = cx.case_dir()?;
            let input = if truncated {
                let p = d.join("00.mcap");
                std::fs::copy(&bag, &p)?;
                let len = std::fs::metadata(&p)?.len() as usize;
                truncate(p.clone(), len * 2 / 3)?;
                p
            } else {
                bag.clone()
            };
            let out = d.join("out.mcap");
            let mut args = os(&[&"--dataset", &"rosbag", &"--bag", &input, &"--out", &out]);
            args.extend(extra.iter().map(OsString::from));
            cases.push(Case {
                name: name.into(),
                stage: "preprocess",
                program: pre.clone(),
                args,
                code,
                needles: needles.iter().map(|s| s.to_string()).collect(),
                output: out,
            });
            Ok(())
        };
    case(
        "bag truncated (the recorder killed)",
        1,
        &["00.mcap", "truncated"],
        &["--pose-topic", "/odom"],
        true,
    )?;
    case(
        "bag: no such LiDAR topic",
        2,
        &["/velodyne", "/velodyne_points (sensor_msgs/PointCloud2"],
        &["--lidar-topic", "/velodyne", "--pose-topic", "/odom"],
        false,
    )?;
    case(
        "bag: two pose topics, none named",
        2,
        &[
            "--pose-topic",
            "/odom (nav_msgs/Odometry",
            "/tf (tf2_msgs/TFMessage",
        ],
        &[],
        false,
    )?;
    case(
        "bag: no tf path from the LiDAR to --map-frame",
        1,
        &[
            "00.mcap",
            "velodyne",
            "world",
            "frames: base_link, camera, map, odom, velodyne",
        ],
        &["--pose-topic", "/tf", "--map-frame", "world"],
        false,
    )?;
    case(
        "bag: no image within --max-dt of any scan",
        1,
        &["00.mcap", "/camera/image_raw", "within 1 ms"],
        &["--pose-topic", "/odom", "--max-dt", "1"],
        false,
    )?;
    Ok(cases)
}
