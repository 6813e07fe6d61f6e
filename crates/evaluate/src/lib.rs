//! The report of liploc-evaluate (`liploc.report/1`) and its tables. Recall itself is
//! [`liploc_metrics::recall`], shared with liploc-train's validation.

use serde::{Deserialize, Serialize};

pub use liploc_metrics::recall::{recall_at_k, Distance, Recall};

pub mod strip;

pub const REPORT_FORMAT: &str = "liploc.report/1";
pub const MAX_K: usize = 25;

/// One direction of one evaluation in a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DirectionReport {
    /// `2D->3D` (camera queries, LiDAR database) or `3D->2D`.
    pub direction: String,
    pub dataset: String,
    /// The query sequence.
    pub sequence: String,
    /// The database sequence (the map).
    #[serde(default)]
    pub database_sequence: String,
    pub recall: Recall,
    /// Scored the release's way (raw dot product, translation y and z), from a second
    /// top-K file: what the paper's numbers are comparable to.
    #[serde(default)]
    pub release_recall: Option<Recall>,
}

impl DirectionReport {
    /// `08`, or `9 -> 0` when the database is another sequence.
    pub fn sequences(&self) -> String {
        if self.database_sequence.is_empty() || self.database_sequence == self.sequence {
            self.sequence.clone()
        } else {
            format!("{} -> {}", self.sequence, self.database_sequence)
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub format: String,
    pub name: String,
    pub threshold_m: f64,
    pub distance: Distance,
    pub distance_description: String,
    pub directions: Vec<DirectionReport>,
    /// Paper numbers for the same experiment, when it is one of the paper's: R@1, R@5, R@20.
    pub reference: Option<[f64; 3]>,
    pub inputs: Vec<liploc_core::provenance::InputHash>,
    pub tool_version: String,
}

/// recall@k with three decimals, `-` beyond the list.
fn at(v: &[f64], k: usize) -> String {
    v.get(k - 1)
        .map(|v| format!("{v:.3}"))
        .unwrap_or("-".into())
}

impl Report {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# {}\n\nRecall@K at {} m, distance: {}.\n\n| direction | query -> database | queries | R@1 | R@5 | R@20 | chance R@1 | chance R@5 | chance R@20 |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
            self.name, self.threshold_m, self.distance_description
        );
        for d in &self.directions {
            let (r, c) = (&d.recall.recall, &d.recall.chance);
            s += &format!(
                "| {} | {} {} | {} (+{} without pose; {} of them with no database frame within {} m) | {} | {} | {} | {} | {} | {} |\n",
                d.direction,
                d.dataset,
                d.sequences(),
                d.recall.queries_evaluated,
                d.recall.queries_without_pose,
                d.recall.queries_without_positive,
                self.threshold_m,
                at(r, 1),
                at(r, 5),
                at(r, 20),
                at(c, 1),
                at(c, 5),
                at(c, 20)
            );
        }
        for d in &self.directions {
            let p = &d.recall.recall_with_positive;
            s += &format!(
                "\n{}: over the {} queries that have a database frame within {} m: R@1 {}, R@5 {}, R@20 {}.\n",
                d.direction,
                d.recall.queries_evaluated - d.recall.queries_without_positive,
                self.threshold_m,
                at(p, 1),
                at(p, 5),
                at(p, 20)
            );
            if let Some(rr) = &d.release_recall {
                s += &format!(
                    "{}: release-scored (raw dot product, translation y, z): R@1 {}, R@5 {}, R@20 {}.\n",
                    d.direction,
                    at(&rr.recall, 1),
                    at(&rr.recall, 5),
                    at(&rr.recall, 20)
                );
            }
        }
        if let Some([a, b, c]) = self.reference {
            s += &format!("\nPaper (same experiment): R@1 {a:.3}, R@5 {b:.3}, R@20 {c:.3}.\n");
        }
        s
    }
}

/// Several reports as one Markdown table (R@1/5/20 per direction, paper numbers beside).
/// When a report carries the release's scoring, its columns stand just before the paper's,
/// since those are the numbers the paper's are comparable to.
pub fn combined_table(reports: &[Report]) -> String {
    let release = reports
        .iter()
        .flat_map(|r| &r.directions)
        .any(|d| d.release_recall.is_some());
    let mut head = String::from(
        "| experiment | direction | query -> database | R@1 | R@5 | R@20 | chance R@1 |",
    );
    let mut rule = String::from("| --- | --- | --- | --- | --- | --- | --- |");
    if release {
        head += " release-scored R@1 | release-scored R@5 | release-scored R@20 |";
        rule += " --- | --- | --- |";
    }
    head += " paper R@1 | paper R@5 | paper R@20 |\n";
    rule += " --- | --- | --- |\n";
    let mut s = head + &rule;
    for r in reports {
        let paper = |i: usize| {
            r.reference
                .map(|x| format!("{:.3}", x[i]))
                .unwrap_or("-".into())
        };
        for d in &r.directions {
            let v = &d.recall.recall;
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {:.3} |",
                r.name,
                d.direction,
                d.sequences(),
                at(v, 1),
                at(v, 5),
                at(v, 20),
                d.recall.chance.first().copied().unwrap_or(0.0),
            );
            if release {
                let rr = d
                    .release_recall
                    .as_ref()
                    .map(|x| x.recall.as_slice())
                    .unwrap_or(&[]);
                s += &format!(" {} | {} | {} |", at(rr, 1), at(rr, 5), at(rr, 20));
            }
            s += &format!(" {} | {} | {} |\n", paper(0), paper(1), paper(2));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recall(r1: f64) -> Recall {
        Recall {
            recall: vec![r1; 20],
            queries_evaluated: 10,
            queries_without_pose: 0,
            database_frames: 10,
            chance: vec![0.1; 20],
            queries_without_positive: 2,
            recall_with_positive: vec![r1 * 1.25; 20],
        }
    }

    fn report(release: Option<Recall>) -> Report {
        Report {
            format: REPORT_FORMAT.into(),
            name: "exp".into(),
            threshold_m: 20.0,
            distance: Distance::Ground,
            distance_description: "ground".into(),
            directions: vec![DirectionReport {
                direction: "2D->3D".into(),
                dataset: "kitti".into(),
                sequence: "9".into(),
                database_sequence: "0".into(),
                recall: recall(0.4),
                release_recall: release,
            }],
            reference: Some([0.5, 0.6, 0.7]),
            inputs: vec![],
            tool_version: "0".into(),
        }
    }

    #[test]
    fn tables_name_both_sequences_and_put_release_scores_beside_the_paper() {
        let plain = combined_table(&[report(None)]);
        assert!(
            plain.contains("| 9 -> 0 | 0.400 | 0.400 | 0.400 | 0.100 | 0.500 |"),
            "{plain}"
        );
        assert!(!plain.contains("release-scored"));
        let both = combined_table(&[report(Some(recall(0.3))), report(None)]);
        assert!(
            both.contains(
                "release-scored R@1 | release-scored R@5 | release-scored R@20 | paper R@1"
            ),
            "{both}"
        );
        assert!(
            both.contains("| 0.100 | 0.300 | 0.300 | 0.300 | 0.500 | 0.600 | 0.700 |"),
            "{both}"
        );
        assert!(both.contains("| 0.100 | - | - | - | 0.500 |"), "{both}");
        let md = report(Some(recall(0.3))).markdown();
        assert!(
            md.contains("2 of them with no database frame within 20 m"),
            "{md}"
        );
        assert!(
            md.contains("over the 8 queries") && md.contains("R@1 0.500"),
            "{md}"
        );
        assert!(
            md.contains("release-scored (raw dot product, translation y, z): R@1 0.300"),
            "{md}"
        );
    }

    #[test]
    fn older_reports_without_the_new_fields_still_read() {
        let mut v = serde_json::to_value(report(None)).unwrap();
        let d = &mut v["directions"][0];
        d.as_object_mut().unwrap().remove("database_sequence");
        d.as_object_mut().unwrap().remove("release_recall");
        d["recall"]
            .as_object_mut()
            .unwrap()
            .remove("queries_without_positive");
        d["recall"]
            .as_object_mut()
            .unwrap()
            .remove("recall_with_positive");
        let r: Report = serde_json::from_value(v).unwrap();
        assert_eq!(r.directions[0].sequences(), "9");
    }
}
