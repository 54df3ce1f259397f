//! Named, typed ports: an operator declares its inputs or outputs once, as
//! an enum made by [`ports!`](crate::ports), and uses the enum's variants to
//! send and to tell inputs apart. The port list the engine sees and the
//! indices the operator uses come from the same declaration, so reordering
//! it cannot misroute a message.

use crate::operator::PortSpec;

/// A set of ports declared with [`ports!`](crate::ports).
pub trait Ports: Copy + Sized + 'static {
    /// Every port, in declaration order (the order the engine numbers them).
    const ALL: &'static [Self];

    /// The port's declaration: name, type, doc.
    fn spec(self) -> PortSpec;

    /// Its position among [`Ports::ALL`].
    fn index(self) -> usize;

    /// Every port's declaration, for `BuiltinOperator::inputs`/`outputs`.
    fn specs() -> Vec<PortSpec> {
        Self::ALL.iter().map(|port| port.spec()).collect()
    }

    /// The port the engine numbered `index` (what `process` and `consume` receive).
    fn of(index: usize) -> Result<Self, UnknownPort> {
        Self::ALL.get(index).copied().ok_or(UnknownPort { index, count: Self::ALL.len() })
    }
}

/// The engine passed a port number the operator does not declare (a bug).
#[derive(Debug, thiserror::Error)]
#[error("port {index} does not exist: the operator declares {count}")]
pub struct UnknownPort {
    /// The number given.
    pub index: usize,
    /// How many ports there are.
    pub count: usize,
}

/// A port by number: a declared port, or a bare number for operators whose
/// ports are made at run time (plugins, `debug.json`). [`Outputs::send`](crate::Outputs::send)
/// and [`BuildContext::is_wired`](crate::BuildContext::is_wired) take either.
pub trait PortIndex: Copy {
    /// The port's number.
    fn index(self) -> usize;
}

impl<P: Ports> PortIndex for P {
    fn index(self) -> usize {
        Ports::index(self)
    }
}

impl PortIndex for usize {
    fn index(self) -> usize {
        self
    }
}

/// Declares an operator's ports as an enum implementing [`Ports`]: each
/// variant names its [`PortSpec`].
///
/// ```
/// use flow_engine::{PortSpec, PortType, ports};
///
/// ports! {
///     /// What the operator sends.
///     enum Out {
///         Pose => PortSpec::new("pose", PortType::Pose, "The pose"),
///         Status => PortSpec::new("status", PortType::Scalar, "How it went"),
///     }
/// }
/// # use flow_engine::ports::Ports;
/// assert_eq!(Out::Status.index(), 1);
/// assert_eq!(Out::specs()[1].name, "status");
/// ```
#[macro_export]
macro_rules! ports {
    ($(#[$meta:meta])* $vis:vis enum $name:ident { $($(#[$vmeta:meta])* $variant:ident => $spec:expr),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        $vis enum $name {
            $($(#[$vmeta])* $variant),+
        }

        impl $crate::ports::Ports for $name {
            const ALL: &'static [Self] = &[$($name::$variant),+];

            fn spec(self) -> $crate::PortSpec {
                match self {
                    $($name::$variant => $spec),+
                }
            }

            fn index(self) -> usize {
                self as usize
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::payload::PortType;

    crate::ports! {
        enum In {
            Left => PortSpec::new("left", PortType::Image, ""),
            Right => PortSpec::new("right", PortType::Image, "").optional(),
        }
    }

    #[test]
    fn indices_follow_the_declaration() {
        assert_eq!(In::specs().iter().map(|s| s.name.as_ref()).collect::<Vec<_>>(), ["left", "right"]);
        assert_eq!(In::of(1).unwrap(), In::Right);
        assert!(!In::Right.spec().required);
        assert_eq!(In::of(2).unwrap_err().to_string(), "port 2 does not exist: the operator declares 2");
        assert_eq!(PortIndex::index(In::Right), 1);
    }
}
