//! A small safe binding to liblsl, the Lab Streaming Layer's own library, loaded at run time from
//! a path (the copy in the `pylsl` wheel; `scripts/setup.sh` puts it in `.lsl/lib/`): its clock,
//! stream descriptions with their XML `<desc>`, and outlets of float or string samples. The
//! configuration that keeps discovery on this machine ([`MACHINE_ONLY_CONFIG`]) is applied
//! before anything else unless a lab's own file is named ([`Discovery`]).
//!
//! # Layout
//! - `ffi`: the one module with `unsafe`: the C functions and the raw handles.
//! - this file: [`Library`], [`StreamSpec`] and its [`Element`]s, [`Outlet`].

mod ffi;

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// liblsl's configuration that keeps every discovery packet on 127.0.0.1 (`lsl_api.cfg`).
pub const MACHINE_ONLY_CONFIG: &str = include_str!("../lsl_api.cfg");

/// What went wrong with liblsl.
#[derive(Debug, thiserror::Error)]
pub enum LslError {
    /// The library could not be loaded (or lacks a function).
    #[error("cannot load liblsl from {}: {message}", path.display())]
    Load {
        /// The path tried.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A lab's configuration file cannot be read.
    #[error("cannot read the LSL configuration {}: {message}", path.display())]
    Config {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// A liblsl call failed.
    #[error("{call} failed: {message}")]
    Call {
        /// The C function.
        call: &'static str,
        /// liblsl's reason.
        message: String,
    },
    /// A stream description or sample this crate refuses before calling liblsl.
    #[error("{0}")]
    Invalid(String),
}

/// Where liblsl looks for streams and announces its own.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Discovery {
    /// Only this machine ([`MACHINE_ONLY_CONFIG`]).
    MachineOnly,
    /// A lab's `lsl_api.cfg` (wider scopes, known peers), read by liblsl.
    File(PathBuf),
}

/// The loaded liblsl.
pub struct Library {
    api: Arc<ffi::Api>,
    path: PathBuf,
    discovery: Discovery,
}

impl std::fmt::Debug for Library {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Library").field("path", &self.path).field("discovery", &self.discovery).finish()
    }
}

fn c_string(what: &str, text: &str) -> Result<CString, LslError> {
    CString::new(text).map_err(|_| LslError::Invalid(format!("{what} {text:?} holds a NUL character")))
}

impl Library {
    /// Loads liblsl from `path` and applies `discovery` before any other call. Load it once per
    /// process: liblsl reads its configuration once, on first use.
    pub fn load(path: &Path, discovery: Discovery) -> Result<Self, LslError> {
        let api = ffi::Api::load(path)?;
        match &discovery {
            Discovery::MachineOnly => api.set_config_content(&c_string("config", MACHINE_ONLY_CONFIG)?),
            Discovery::File(file) => {
                std::fs::File::open(file)
                    .map_err(|e| LslError::Config { path: file.clone(), message: e.to_string() })?;
                let name = file
                    .to_str()
                    .ok_or_else(|| LslError::Config { path: file.clone(), message: "the path is not UTF-8".into() })?;
                api.set_config_filename(&c_string("config path", name)?);
            }
        }
        Ok(Self { api: Arc::new(api), path: path.to_owned(), discovery })
    }

    /// liblsl's version, `major.minor`.
    pub fn version(&self) -> String {
        let v = self.api.library_version();
        format!("{}.{}", v / 100, v % 100)
    }

    /// Where it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The discovery configuration applied.
    pub fn discovery(&self) -> &Discovery {
        &self.discovery
    }

    /// Seconds on LSL's clock (the machine's monotonic clock), the timestamps of every sample.
    pub fn local_clock(&self) -> f64 {
        self.api.local_clock()
    }

    /// Opens an outlet for `spec` (announced on the network the configuration allows).
    pub fn outlet(&self, spec: &StreamSpec) -> Result<Outlet, LslError> {
        if spec.channel_count == 0 {
            return Err(LslError::Invalid(format!("stream {:?} has no channels", spec.name)));
        }
        let channels = i32::try_from(spec.channel_count)
            .map_err(|_| LslError::Invalid(format!("stream {:?} has too many channels", spec.name)))?;
        if !(spec.rate_hz >= 0.0 && spec.rate_hz.is_finite()) {
            return Err(LslError::Invalid(format!("stream {:?} has rate {} Hz", spec.name, spec.rate_hz)));
        }
        let format = match spec.format {
            Format::Float32 => ffi::FORMAT_FLOAT32,
            Format::String => ffi::FORMAT_STRING,
        };
        let info = ffi::RawInfo::new(
            &self.api,
            &c_string("stream name", &spec.name)?,
            &c_string("stream type", &spec.kind)?,
            channels,
            spec.rate_hz,
            format,
            &c_string("source id", &spec.source_id)?,
        )?;
        let desc = info.desc();
        for element in &spec.desc {
            write_element(&desc, element)?;
        }
        let raw = info.outlet(&self.api, MAX_BUFFERED_SECS)?;
        Ok(Outlet { raw, channel_count: spec.channel_count, format: spec.format, name: spec.name.clone() })
    }
}

/// Seconds of samples an outlet keeps for a slow inlet.
const MAX_BUFFERED_SECS: i32 = 30;

fn write_element(parent: &ffi::RawXml<'_>, element: &Element) -> Result<(), LslError> {
    let name = c_string("element", &element.name)?;
    match &element.value {
        Some(value) => parent.append_value(&name, &c_string("value", value)?),
        None => {
            let node = parent.append_child(&name);
            for child in &element.children {
                write_element(&node, child)?;
            }
        }
    }
    Ok(())
}

/// A stream's sample type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// 32-bit floats.
    Float32,
    /// Text.
    String,
}

/// An element of a stream's XML description: a value (`<name>value</name>`) or children.
#[derive(Clone, Debug, PartialEq)]
pub struct Element {
    /// The tag.
    pub name: String,
    /// Its text, for a leaf.
    pub value: Option<String>,
    /// Its children, for a node.
    pub children: Vec<Element>,
}

impl Element {
    /// `<name>` with children to come.
    pub fn node(name: &str, children: Vec<Element>) -> Self {
        Self { name: name.to_owned(), value: None, children }
    }

    /// `<name>value</name>`.
    pub fn leaf(name: &str, value: impl ToString) -> Self {
        Self { name: name.to_owned(), value: Some(value.to_string()), children: Vec::new() }
    }
}

/// What an outlet announces.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamSpec {
    /// The stream's name.
    pub name: String,
    /// Its content type (`MoCap`, `Markers`, ...).
    pub kind: String,
    /// Channels per sample.
    pub channel_count: usize,
    /// Nominal rate (Hz); 0 for an irregular stream.
    pub rate_hz: f64,
    /// Sample type.
    pub format: Format,
    /// A stable id, so an inlet reconnects to the stream after a restart.
    pub source_id: String,
    /// The children of `<desc>`.
    pub desc: Vec<Element>,
}

/// An open outlet; dropping it ends the stream for its inlets.
pub struct Outlet {
    raw: ffi::RawOutlet,
    channel_count: usize,
    format: Format,
    name: String,
}

impl std::fmt::Debug for Outlet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outlet").field("name", &self.name).field("channels", &self.channel_count).finish()
    }
}

impl Outlet {
    /// Pushes a float sample stamped `timestamp` (LSL clock seconds).
    pub fn push_f32(&self, sample: &[f32], timestamp: f64) -> Result<(), LslError> {
        if self.format != Format::Float32 || sample.len() != self.channel_count {
            return Err(LslError::Invalid(format!(
                "stream {:?} takes {} {:?} channels, not {} floats",
                self.name,
                self.channel_count,
                self.format,
                sample.len()
            )));
        }
        self.raw.push_f32(sample, timestamp)
    }

    /// Pushes a text sample stamped `timestamp` (LSL clock seconds).
    pub fn push_strings(&self, sample: &[&str], timestamp: f64) -> Result<(), LslError> {
        if self.format != Format::String || sample.len() != self.channel_count {
            return Err(LslError::Invalid(format!(
                "stream {:?} takes {} {:?} channels, not {} strings",
                self.name,
                self.channel_count,
                self.format,
                sample.len()
            )));
        }
        let texts = sample.iter().map(|s| c_string("sample", s)).collect::<Result<Vec<_>, _>>()?;
        self.raw.push_strings(&texts, timestamp)
    }

    /// Whether an inlet is connected.
    pub fn have_consumers(&self) -> bool {
        self.raw.have_consumers()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_library_is_an_error_naming_the_path() {
        let error = Library::load(Path::new("/nonexistent/liblsl.so"), Discovery::MachineOnly).unwrap_err();
        assert!(error.to_string().contains("/nonexistent/liblsl.so"), "{error}");
    }

    #[test]
    fn the_machine_only_config_keeps_discovery_on_loopback() {
        for line in
            ["IPv6 = disable", "ResolveScope = machine", "MachineAddresses = {127.0.0.1}", "KnownPeers = {127.0.0.1}"]
        {
            assert!(MACHINE_ONLY_CONFIG.lines().any(|l| l.trim() == line), "missing {line}");
        }
    }
}
