//! Open message types: a kind of message the engine does not know, declared
//! once by the operator (or plugin) that owns it.
//!
//! A Rust type becomes a message type by deriving `Serialize`, `Deserialize`
//! and `JsonSchema` and implementing [`MessageKind`]: that one declaration
//! gives its port type name, its schema, how it crosses the plugin ABI (its
//! JSON bytes), how `mcap.record` writes it (a `json` channel with a
//! `jsonschema` schema, on the kind's topic) and how `debug.json` prints it.
//! Plugins declare types by name and schema, without a Rust type; their
//! messages travel as the bytes the plugin wrote.
//!
//! Types are interned by name for the life of the process, so a
//! [`MessageType`] is a copyable pointer and two declarations of one name are
//! one type (and must agree on its schema).

use std::any::{Any, TypeId};
use std::collections::HashMap;
use std::fmt;
use std::sync::{Arc, Mutex, OnceLock};

use bytes::Bytes;
use schemars::JsonSchema;
use serde::Serialize;
use serde::de::DeserializeOwned;

/// A message type defined outside the engine, in one place.
pub trait MessageKind: Serialize + DeserializeOwned + JsonSchema + fmt::Debug + Send + Sync + 'static {
    /// The port type name listings show, e.g. `gyroscope`.
    const NAME: &'static str;
    /// The schema name in recordings, e.g. `flow.Gyroscope`.
    const SCHEMA: &'static str;
    /// The MCAP topic `mcap.record` writes it to.
    const TOPIC: &'static str;
    /// Queue capacity of an edge of this type when the graph sets none.
    const CAPACITY: usize = 256;
}

/// How a declared type's messages are encoded, and where they are recorded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeDecl {
    /// The port type name, e.g. `gyroscope`.
    pub name: String,
    /// The schema's name, e.g. `flow.Gyroscope`.
    pub schema_name: String,
    /// How the schema is written: `jsonschema`, `protobuf`, ... (MCAP's names).
    pub schema_encoding: String,
    /// The schema itself.
    pub schema: Vec<u8>,
    /// How each message is encoded: `json`, `protobuf`, ... (MCAP's names).
    pub message_encoding: String,
    /// The MCAP topic it records to.
    pub topic: String,
    /// Queue capacity when the graph sets none.
    pub capacity: usize,
    /// Who declared it first: `built-in`, or a plugin's path.
    pub origin: String,
}

/// What the engine knows of a type: its declaration, and for Rust types how
/// to encode, decode and print a value.
pub struct TypeInfo {
    decl: TypeDecl,
    /// Set once a Rust type declares it (before any plugin does, for flow's own).
    codec: OnceLock<Codec>,
}

/// A Rust message value of any declared type.
type AnyValue = dyn Any + Send + Sync;

/// Type-erased serde for one Rust [`MessageKind`].
struct Codec {
    rust: TypeId,
    encode: fn(&AnyValue) -> Result<Vec<u8>, String>,
    decode: fn(&[u8]) -> Result<Arc<AnyValue>, String>,
}

impl TypeInfo {
    /// The declaration.
    pub fn decl(&self) -> &TypeDecl {
        &self.decl
    }
}

/// A declared message type: a pointer to its interned [`TypeInfo`].
#[derive(Clone, Copy)]
pub struct MessageType(&'static TypeInfo);

impl PartialEq for MessageType {
    fn eq(&self, other: &Self) -> bool {
        std::ptr::eq(self.0, other.0)
    }
}

impl Eq for MessageType {}

impl std::hash::Hash for MessageType {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        std::ptr::hash(self.0, state);
    }
}

impl fmt::Debug for MessageType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "MessageType({})", self.0.decl.name)
    }
}

/// Two declarations of one type name disagree.
#[derive(Debug, thiserror::Error)]
#[error(
    "message type `{name}` from {new} has schema {new_schema}, but {existing} declared it with {existing_schema}: one name is one type"
)]
pub struct TypeConflict {
    /// The name.
    pub name: String,
    /// Who declared it first.
    pub existing: String,
    /// Their schema name and encodings.
    pub existing_schema: String,
    /// Who declared it again.
    pub new: String,
    /// Their schema name and encodings.
    pub new_schema: String,
}

/// Every type declared in this process, by name. Entries are leaked on
/// purpose: there are a handful, they live as long as the process, and a
/// `&'static` makes [`MessageType`] a copyable pointer.
static TYPES: Mutex<Option<HashMap<String, &'static TypeInfo>>> = Mutex::new(None);

fn describe_schema(decl: &TypeDecl) -> String {
    format!("`{}` ({} schema, {} messages)", decl.schema_name, decl.schema_encoding, decl.message_encoding)
}

fn intern(decl: TypeDecl) -> Result<MessageType, TypeConflict> {
    let mut types = TYPES.lock().unwrap_or_else(|p| p.into_inner());
    let types = types.get_or_insert_with(HashMap::new);
    if let Some(existing) = types.get(&decl.name) {
        let same = existing.decl.schema_name == decl.schema_name
            && existing.decl.schema_encoding == decl.schema_encoding
            && existing.decl.message_encoding == decl.message_encoding
            && existing.decl.schema == decl.schema;
        if !same {
            return Err(TypeConflict {
                name: decl.name.clone(),
                existing: existing.decl.origin.clone(),
                existing_schema: describe_schema(&existing.decl),
                new: decl.origin.clone(),
                new_schema: describe_schema(&decl),
            });
        }
        return Ok(MessageType(existing));
    }
    let info: &'static TypeInfo = Box::leak(Box::new(TypeInfo { decl, codec: OnceLock::new() }));
    types.insert(info.decl.name.clone(), info);
    Ok(MessageType(info))
}

fn encode_as<T: MessageKind>(value: &AnyValue) -> Result<Vec<u8>, String> {
    let value = value.downcast_ref::<T>().ok_or_else(|| format!("a value that is not a {}", T::NAME))?;
    serde_json::to_vec(value).map_err(|e| e.to_string())
}

fn decode_as<T: MessageKind>(bytes: &[u8]) -> Result<Arc<AnyValue>, String> {
    let value: T = serde_json::from_slice(bytes).map_err(|e| format!("not a {} message: {e}", T::NAME))?;
    Ok(Arc::new(value))
}

/// The JSON schema of `T`, as recordings carry it.
pub fn json_schema_of<T: JsonSchema>() -> Vec<u8> {
    serde_json::to_vec(&crate::params::schema_of::<T>()).unwrap_or_default()
}

impl MessageType {
    /// The type of Rust messages `T`, declared on first use.
    ///
    /// # Panics
    /// If a plugin declared `T::NAME` with another schema before any Rust
    /// code used `T` (built-in types are used when operators register, before
    /// plugins load), or two Rust types share a name: bugs in flow.
    pub fn of<T: MessageKind>() -> Self {
        // Every message sent calls this: after the first, a lookup.
        if let Some(ty) = Self::named(T::NAME)
            && let Some(codec) = ty.0.codec.get()
        {
            assert!(codec.rust == TypeId::of::<T>(), "two Rust types declare the message type `{}`", T::NAME);
            return ty;
        }
        let decl = TypeDecl {
            name: T::NAME.into(),
            schema_name: T::SCHEMA.into(),
            schema_encoding: "jsonschema".into(),
            schema: json_schema_of::<T>(),
            message_encoding: "json".into(),
            topic: T::TOPIC.into(),
            capacity: T::CAPACITY,
            origin: "built-in".into(),
        };
        let ty = intern(decl).unwrap_or_else(|conflict| panic!("{conflict}"));
        let codec = ty.0.codec.get_or_init(|| Codec {
            rust: TypeId::of::<T>(),
            encode: encode_as::<T>,
            decode: decode_as::<T>,
        });
        assert!(codec.rust == TypeId::of::<T>(), "two Rust types declare the message type `{}`", T::NAME);
        ty
    }

    /// Declares a type known only by its schema (a plugin's), or finds the
    /// one already declared with that name and schema.
    pub fn declare(decl: TypeDecl) -> Result<Self, TypeConflict> {
        intern(decl)
    }

    /// The type declared as `name`, if any.
    pub fn named(name: &str) -> Option<Self> {
        let types = TYPES.lock().unwrap_or_else(|p| p.into_inner());
        types.as_ref()?.get(name).copied().map(MessageType)
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        &self.0.decl.name
    }

    /// Its declaration.
    pub fn decl(self) -> &'static TypeDecl {
        &self.0.decl
    }
}

/// Why a typed payload could not be read as a Rust type.
#[derive(Debug, thiserror::Error)]
pub enum TypedError {
    /// The payload is of another type.
    #[error("expected a {expected} message, got {got}")]
    WrongType {
        /// What was asked for.
        expected: &'static str,
        /// What it is.
        got: &'static str,
    },
    /// Its bytes do not decode (a plugin wrote them).
    #[error("{0}")]
    Decode(String),
}

/// How a [`Typed`] payload holds its value.
#[derive(Clone)]
enum Repr {
    /// A Rust value, encoded only when it crosses to a plugin or a file.
    Value(Arc<AnyValue>),
    /// Encoded bytes, as a plugin or a recording gave them.
    Encoded(Bytes),
}

/// A message of a declared type.
#[derive(Clone)]
pub struct Typed {
    ty: MessageType,
    repr: Repr,
}

impl fmt::Debug for Typed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Typed({})", self.ty.name())
    }
}

impl PartialEq for Typed {
    fn eq(&self, other: &Self) -> bool {
        self.ty == other.ty && self.encoded().ok() == other.encoded().ok()
    }
}

impl Typed {
    /// A message holding `value`.
    pub fn new<T: MessageKind>(value: T) -> Self {
        Self { ty: MessageType::of::<T>(), repr: Repr::Value(Arc::new(value)) }
    }

    /// A message of type `ty` from its encoded bytes.
    pub fn from_encoded(ty: MessageType, bytes: Bytes) -> Self {
        Self { ty, repr: Repr::Encoded(bytes) }
    }

    /// Its type.
    pub fn message_type(&self) -> MessageType {
        self.ty
    }

    /// The value as `T`: shared if a Rust operator sent it, decoded if a plugin did.
    pub fn get<T: MessageKind>(&self) -> Result<Arc<T>, TypedError> {
        if self.ty.name() != T::NAME {
            return Err(TypedError::WrongType { expected: T::NAME, got: self.ty.name() });
        }
        let wrong = || TypedError::WrongType { expected: T::NAME, got: self.ty.name() };
        match &self.repr {
            Repr::Value(value) => value.clone().downcast::<T>().map_err(|_| wrong()),
            Repr::Encoded(bytes) => {
                let value: T = serde_json::from_slice(bytes).map_err(|e| TypedError::Decode(e.to_string()))?;
                Ok(Arc::new(value))
            }
        }
    }

    /// The bytes in the type's message encoding (what plugins and recordings see).
    pub fn encoded(&self) -> Result<Bytes, String> {
        match &self.repr {
            Repr::Encoded(bytes) => Ok(bytes.clone()),
            Repr::Value(value) => {
                let codec = self.ty.0.codec.get().ok_or("a value of a type without a codec")?;
                (codec.encode)(value.as_ref()).map(Bytes::from)
            }
        }
    }

    /// The message for a person to read: the value itself for JSON types,
    /// the size for others.
    pub fn describe(&self) -> serde_json::Value {
        let decl = self.ty.decl();
        let encoded = self.encoded();
        match encoded {
            Ok(bytes) if decl.message_encoding == "json" => serde_json::from_slice(&bytes)
                .unwrap_or_else(|e| serde_json::json!({ "undecodable": e.to_string(), "len": bytes.len() })),
            Ok(bytes) => serde_json::json!({ "encoding": decl.message_encoding, "len": bytes.len() }),
            Err(error) => serde_json::json!({ "error": error }),
        }
    }

    /// Checks that encoded bytes decode as the type's Rust value, where it has one.
    pub fn validate(&self) -> Result<(), String> {
        match (&self.repr, self.ty.0.codec.get()) {
            (Repr::Encoded(bytes), Some(codec)) => (codec.decode)(bytes).map(|_| ()),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
    struct Sample {
        value: f64,
    }

    impl MessageKind for Sample {
        const NAME: &'static str = "test.sample";
        const SCHEMA: &'static str = "flow.test.Sample";
        const TOPIC: &'static str = "/test/sample";
    }

    #[test]
    fn a_rust_value_round_trips_through_its_bytes() {
        let typed = Typed::new(Sample { value: 0.1 + 0.2 });
        let bytes = typed.encoded().unwrap();
        let back = Typed::from_encoded(MessageType::of::<Sample>(), bytes);
        assert_eq!(back.get::<Sample>().unwrap().value.to_bits(), (0.1f64 + 0.2).to_bits());
        assert_eq!(typed, back);
        assert_eq!(typed.describe(), serde_json::json!({ "value": 0.30000000000000004 }));
    }

    #[test]
    fn one_name_is_one_type_and_a_different_schema_is_refused() {
        let ty = MessageType::of::<Sample>();
        assert_eq!(MessageType::named("test.sample"), Some(ty));
        let mut decl = ty.decl().clone();
        decl.origin = "a plugin".into();
        assert_eq!(MessageType::declare(decl.clone()).unwrap(), ty);
        decl.schema_name = "other.Sample".into();
        let err = MessageType::declare(decl).unwrap_err().to_string();
        assert!(err.contains("`test.sample` from a plugin has schema `other.Sample`"), "{err}");
    }

    #[test]
    fn reading_as_the_wrong_type_is_an_error() {
        #[derive(Debug, Serialize, Deserialize, JsonSchema)]
        struct Other;
        impl MessageKind for Other {
            const NAME: &'static str = "test.other";
            const SCHEMA: &'static str = "flow.test.Other";
            const TOPIC: &'static str = "/test/other";
        }
        let typed = Typed::new(Sample { value: 1.0 });
        assert!(matches!(typed.get::<Other>(), Err(TypedError::WrongType { .. })));
        let garbage = Typed::from_encoded(MessageType::of::<Sample>(), Bytes::from_static(b"{"));
        assert!(garbage.validate().is_err());
        assert!(matches!(garbage.get::<Sample>(), Err(TypedError::Decode(_))));
    }
}
