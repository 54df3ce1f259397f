//! The wall clock as people read it: UTC dates and times.

use world_magnetic_model::time::OffsetDateTime;

/// UTC at `unix_ns`, RFC 3339 with milliseconds (`2026-12-15T09:30:00.123Z`).
pub fn utc(unix_ns: i128) -> String {
    let t = OffsetDateTime::from_unix_timestamp_nanos(unix_ns).unwrap_or(OffsetDateTime::UNIX_EPOCH);
    format!(
        "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}.{:03}Z",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second(),
        t.millisecond()
    )
}

/// UTC now, as [`utc`].
pub fn utc_now() -> String {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    utc(now.as_nanos() as i128)
}

/// Today's date (UTC), YYYY-MM-DD.
pub fn today() -> String {
    utc_now()[..10].to_string()
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_is_rfc3339() {
        assert_eq!(super::utc(1_765_791_000_123_000_000), "2025-12-15T09:30:00.123Z");
        assert_eq!(super::utc(0), "1970-01-01T00:00:00.000Z");
    }
}
