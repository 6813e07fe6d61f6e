//! Timestamps: KITTI odometry `times.txt` (seconds since the sequence start) and the KITTI
//! raw / KITTI-360 `timestamps.txt` (`2011-09-26 13:02:25.951199337`, UTC).

use liploc_core::{Error, Result};
use liploc_io::error::read_text;
use std::path::Path;

/// Seconds-per-line file -> nanoseconds.
pub fn read_seconds(path: &Path) -> Result<Vec<u64>> {
    read_text(path)?
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let s: f64 = l.trim().parse().map_err(|_| {
                Error::invalid(
                    path,
                    format!("line {}: '{}' is not a time in seconds", i + 1, l.trim()),
                )
            })?;
            if !(s >= 0.0 && s.is_finite()) {
                return Err(Error::invalid(
                    path,
                    format!("line {}: negative time", i + 1),
                ));
            }
            Ok((s * 1e9).round() as u64)
        })
        .collect()
}

/// Days since 1970-01-01 of a civil date (proleptic Gregorian).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146097 + doe - 719468
}

/// `YYYY-MM-DD HH:MM:SS.fffffffff` -> nanoseconds since the Unix epoch.
pub fn parse_datetime_ns(s: &str) -> Option<u64> {
    let (date, time) = s.trim().split_once(' ')?;
    let mut d = date.split('-').map(|x| x.parse::<i64>());
    let (y, mo, da) = (d.next()?.ok()?, d.next()?.ok()?, d.next()?.ok()?);
    let mut t = time.split(':');
    let (h, mi) = (
        t.next()?.parse::<i64>().ok()?,
        t.next()?.parse::<i64>().ok()?,
    );
    let sec = t.next()?;
    let (whole, frac) = sec.split_once('.').unwrap_or((sec, "0"));
    let whole: i64 = whole.parse().ok()?;
    let frac_digits: String = frac.chars().take(9).collect();
    let frac_ns: i64 = format!("{frac_digits:0<9}").parse().ok()?;
    let secs = days_from_civil(y, mo, da) * 86400 + h * 3600 + mi * 60 + whole;
    u64::try_from(secs * 1_000_000_000 + frac_ns).ok()
}

pub fn read_datetimes(path: &Path) -> Result<Vec<u64>> {
    read_text(path)?
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            parse_datetime_ns(l).ok_or_else(|| {
                Error::invalid(
                    path,
                    format!("line {}: '{}' is not a timestamp", i + 1, l.trim()),
                )
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datetime_by_hand() {
        // `date -d @1317038545 -u` prints Mon Sep 26 12:02:25 UTC 2011.
        assert_eq!(
            parse_datetime_ns("2011-09-26 12:02:25.951199337"),
            Some(1_317_038_545_951_199_337)
        );
        assert_eq!(
            parse_datetime_ns("1970-01-01 00:00:01.5"),
            Some(1_500_000_000)
        );
        assert_eq!(parse_datetime_ns("garbage"), None);
    }
}
