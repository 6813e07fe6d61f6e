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
    }
    assert_eq!(channels, want);
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        *counts.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(counts["/camera/image"], queries);
    assert_eq!(counts["/localization/pose"], queries);
    assert_eq!(counts["/map/poses"], 1);
    assert_eq!(
        counts.get("/ground_truth/pose").copied().unwrap_or(0),
        if with_truth { queries } else { 0 }
    );
}
