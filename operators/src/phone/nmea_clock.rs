//! What one phone's NMEA stream says across sentences: a receiver sends each
//! epoch as several sentences (GGA, GSA, RMC, VTG, ZDA, ...), so a fix gets
//! its accuracy from the latest GSA and its speed from the latest VTG when
//! its own sentence lacks them, and its time from its UTC time of day and
//! the latest date (RMC, ZDA).

use super::protocol::{DAY_NS, Sample, UtcTime, hdop_to_accuracy};

/// One phone's NMEA context.
#[derive(Debug, Default)]
pub struct NmeaClock {
    hdop: Option<f64>,
    speed_mps: Option<f64>,
    bearing_deg: Option<f64>,
    /// The date of the latest dated sentence, days since 1970-01-01.
    days: Option<i64>,
    /// The latest fix time, ns since the epoch (to notice midnight).
    last_ns: Option<i64>,
    /// Host minus UTC clock, ns: the least delayed fix's.
    offset_ns: Option<i64>,
}

impl NmeaClock {
    /// Keeps what a GSA, VTG or ZDA sentence says for the fixes that follow.
    pub fn note(&mut self, sample: &Sample) {
        match *sample {
            Sample::Dilution { hdop } => self.hdop = Some(hdop),
            Sample::Course { speed_mps, bearing_deg } => (self.speed_mps, self.bearing_deg) = (speed_mps, bearing_deg),
            Sample::Date { utc } => self.days = utc.days,
            _ => {}
        }
    }

    /// Fills in what `fix` lacks from the sentences before it, and stamps it
    /// on the host clock when its time and date are known: the fix time plus
    /// the smallest delay seen (`received_ns` minus fix time).
    pub fn complete(&mut self, mut fix: Sample, received_ns: i64) -> (Sample, Option<i64>) {
        let Sample::Fix { accuracy_m, speed_mps, bearing_deg, utc, .. } = &mut fix else { return (fix, None) };
        *accuracy_m = accuracy_m.or(self.hdop.map(hdop_to_accuracy));
        if speed_mps.is_none() && bearing_deg.is_none() {
            (*speed_mps, *bearing_deg) = (self.speed_mps, self.bearing_deg);
        }
        let Some(unix_ns) = utc.and_then(|utc| self.unix_ns(utc)) else { return (fix, None) };
        let offset = self.offset_ns.map_or(received_ns - unix_ns, |o| o.min(received_ns - unix_ns));
        self.offset_ns = Some(offset);
        (fix, Some(unix_ns + offset))
    }

    /// A fix time on the epoch's scale: its own date, or the latest one,
    /// a day on if the time of day wrapped past midnight since.
    fn unix_ns(&mut self, utc: UtcTime) -> Option<i64> {
        if let Some(days) = utc.days {
            self.days = Some(days);
        }
        let mut unix_ns = utc.unix_ns(self.days?);
        if utc.days.is_none() && self.last_ns.is_some_and(|last| unix_ns < last - DAY_NS / 2) {
            self.days = self.days.map(|d| d + 1);
            unix_ns += DAY_NS;
        }
        self.last_ns = Some(unix_ns);
        Some(unix_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phone::protocol::parse_line;

    fn fix_of(sample: &Sample) -> (Option<f64>, Option<f64>, Option<f64>) {
        let Sample::Fix { accuracy_m, speed_mps, bearing_deg, .. } = sample else { panic!("{sample:?}") };
        (*accuracy_m, *speed_mps, *bearing_deg)
    }

    #[test]
    fn an_epoch_of_sentences_makes_one_complete_stamped_fix() {
        let mut clock = NmeaClock::default();
        // Before any date: not stamped by the satellites' clock.
        let gll = parse_line("$GPGLL,4916.45,N,12311.12,W,225444,A,A").unwrap();
        assert_eq!(clock.complete(gll.clone(), 5_000).1, None);
        clock.note(&parse_line("$GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1*39").unwrap());
        clock.note(&parse_line("$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K*48").unwrap());
        clock.note(&parse_line("$GPZDA,201530.00,04,07,2002,00,00*60").unwrap());
        let (fix, stamp) = clock.complete(gll, 1_026_000_000_000_000_000);
        let (accuracy, speed, bearing) = fix_of(&fix);
        assert_eq!(accuracy, Some(1.3 * 5.0));
        assert!((speed.unwrap() - 10.2 / 3.6).abs() < 1e-12);
        assert_eq!(bearing, Some(54.7));
        // 2002-07-04 22:54:44 UTC is 1025823284 s since the epoch; that fix
        // arrived 176716 s later (by the host's clock), the least delay yet.
        let fix_ns = 1_025_823_284_000_000_000;
        assert_eq!(stamp, Some(1_026_000_000_000_000_000));
        // A later fix that arrived 1 s sooner after it was taken moves the offset.
        let later = parse_line("$GPGLL,4916.45,N,12311.12,W,225445,A,A").unwrap();
        let (_, stamp) = clock.complete(later, 1_026_000_000_000_000_000);
        assert_eq!(stamp, Some(1_026_000_000_000_000_000));
        let offset = 1_026_000_000_000_000_000 - (fix_ns + 1_000_000_000);
        assert_eq!(clock.offset_ns, Some(offset));
        // Past midnight the time of day wraps and the date moves on.
        let after_midnight = parse_line("$GPGLL,4916.45,N,12311.12,W,000001,A,A").unwrap();
        let next_day = fix_ns + (DAY_NS - (22 * 3600 + 54 * 60 + 44) * 1_000_000_000) + 1_000_000_000;
        let (_, stamp) = clock.complete(after_midnight, next_day + offset);
        assert_eq!(stamp, Some(next_day + offset));
    }
}
