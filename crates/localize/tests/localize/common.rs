//! Shared by the localize tests: an independent read of the output MCAP.

use std::collections::BTreeMap;
use std::path::Path;

/// Read the MCAP with the mcap crate: channels, schemas, message counts.
pub fn check_mcap(path: &Path, queries: usize, with_truth: bool) {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let channels: BTreeMap<String, String> = summary
        .channels
        .values()
        .map(|c| (c.topic.clone(), c.schema.as_ref().unwrap().name.clone()))
        .collect();
    let mut want = BTreeMap::from([
        ("/camera/image".to_string(), "foxglove.RawImage".to_string()),
        ("/localization/pose".into(), "foxglove.PoseInFrame".into()),
        ("/map/poses".into(), "foxglove.PosesInFrame".into()),
    ]);
    if with_truth {
        want.insert("/ground_truth/pose".into(), "foxglove.PoseInFrame".into());
        want.insert(
            "/localization/error".into(),
            "liploc.LocalizationError".into(),
        );
    }
    assert_eq!(channels, want);
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        *counts.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(counts["/camera/image"], queries);
    assert_eq!(counts["/localization/pose"], queries);
    assert_eq!(counts["/map/poses"], 1);
    for topic in ["/ground_truth/pose", "/localization/error"] {
        assert_eq!(
            counts.get(topic).copied().unwrap_or(0),
            if with_truth { queries } else { 0 },
            "{topic}"
        );
    }
}

/// The JSON messages on `topic`, in file order.
pub fn json_messages(path: &Path, topic: &str) -> Vec<serde_json::Value> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == topic)
        .map(|m| {
            assert_eq!(m.channel.message_encoding, "json");
            serde_json::from_slice(&m.data).unwrap()
        })
        .collect()
}

/// The topics of an MCAP file.
pub fn topics(path: &Path) -> std::collections::BTreeSet<String> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    summary.channels.values().map(|c| c.topic.clone()).collect()
}

/// What a Foxglove layout file reads: each panel's topics, with the message field where
/// a plot names one (`/topic.field`).
pub fn layout_topics(layout: &serde_json::Value) -> Vec<(String, Option<String>)> {
    let mut out = Vec::new();
    for panel in layout["configById"].as_object().unwrap().values() {
        if let Some(t) = panel["imageMode"]["imageTopic"].as_str() {
            out.push((t.to_string(), None));
        }
        if let Some(topics) = panel["topics"].as_object() {
            out.extend(topics.keys().map(|t| (t.clone(), None)));
        }
        for path in panel["paths"].as_array().into_iter().flatten() {
            let value = path["value"].as_str().unwrap();
            let (topic, field) = value.split_once('.').unwrap();
            out.push((topic.to_string(), Some(field.to_string())));
        }
    }
    out
}
