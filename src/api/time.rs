//! Times at the HTTP edge: RFC 3339 text outside, milliseconds since 1970 UTC inside.

use time::OffsetDateTime;
use time::format_description::well_known::Rfc3339;

/// `2026-05-01T10:00:00Z` (or with an offset, or fractional seconds) as milliseconds since
/// 1970 UTC.
pub fn parse_ms(text: &str) -> Result<i64, String> {
    let t = OffsetDateTime::parse(text.trim(), &Rfc3339).map_err(|e| {
        format!("{text:?} is not an RFC 3339 time such as 2026-05-01T10:00:00Z ({e})")
    })?;
    Ok((t.unix_timestamp_nanos() / 1_000_000) as i64)
}

/// Milliseconds since 1970 UTC as RFC 3339 UTC text, to the millisecond.
pub fn format_ms(ms: i64) -> String {
    let t = OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000)
        .unwrap_or(OffsetDateTime::UNIX_EPOCH);
    let (y, mo, d) = (t.year(), t.month() as u8, t.day());
    let (h, mi, s, milli) = (t.hour(), t.minute(), t.second(), t.millisecond());
    format!("{y:04}-{mo:02}-{d:02}T{h:02}:{mi:02}:{s:02}.{milli:03}Z")
}

/// For optional columns.
pub fn format_opt(ms: Option<i64>) -> Option<String> {
    ms.map(format_ms)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_times_round_trip_through_milliseconds() {
        let ms = parse_ms("2026-05-01T10:00:00Z").unwrap();
        assert_eq!(ms, 1_777_629_600_000);
        assert_eq!(format_ms(ms), "2026-05-01T10:00:00.000Z");
        assert_eq!(parse_ms("2026-05-01T12:00:00.250+02:00").unwrap(), ms + 250);
    }

    #[test]
    fn a_date_without_time_is_refused_with_the_text() {
        let e = parse_ms("2026-05-01").unwrap_err();
        assert!(e.contains("2026-05-01"), "{e}");
    }
}
