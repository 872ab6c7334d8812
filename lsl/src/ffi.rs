//! The one place that calls liblsl: its C functions looked up once when the library is loaded,
//! and the raw handles of a stream info and an outlet. Everything above this module is safe.
#![allow(unsafe_code)]

use std::ffi::{CStr, CString, c_char, c_void};
use std::path::Path;
use std::sync::Arc;

use crate::LslError;

type Handle = *mut c_void;

/// liblsl's channel formats (`lsl_channel_format_t`).
pub(crate) const FORMAT_FLOAT32: i32 = 1;
pub(crate) const FORMAT_STRING: i32 = 3;

/// liblsl's C functions this crate uses, resolved from a loaded library.
pub(crate) struct Api {
    library_version: unsafe extern "C" fn() -> i32,
    local_clock: unsafe extern "C" fn() -> f64,
    set_config_content: unsafe extern "C" fn(*const c_char),
    set_config_filename: unsafe extern "C" fn(*const c_char),
    create_streaminfo: unsafe extern "C" fn(*const c_char, *const c_char, i32, f64, i32, *const c_char) -> Handle,
    destroy_streaminfo: unsafe extern "C" fn(Handle),
    get_desc: unsafe extern "C" fn(Handle) -> Handle,
    append_child: unsafe extern "C" fn(Handle, *const c_char) -> Handle,
    append_child_value: unsafe extern "C" fn(Handle, *const c_char, *const c_char) -> Handle,
    create_outlet: unsafe extern "C" fn(Handle, i32, i32) -> Handle,
    destroy_outlet: unsafe extern "C" fn(Handle),
    push_sample_ftp: unsafe extern "C" fn(Handle, *const f32, f64, i32) -> i32,
    push_sample_strtp: unsafe extern "C" fn(Handle, *const *const c_char, f64, i32) -> i32,
    have_consumers: unsafe extern "C" fn(Handle) -> i32,
    last_error: unsafe extern "C" fn() -> *const c_char,
    // Kept last: the functions above point into it and must not outlive it.
    _library: libloading::Library,
}

// liblsl's functions may be called from any thread (its outlets are thread-safe).
unsafe impl Send for Api {}
unsafe impl Sync for Api {}

impl Api {
    /// Loads the shared library at `path` and resolves every function this crate calls.
    pub(crate) fn load(path: &Path) -> Result<Self, LslError> {
        // SAFETY: loading runs the library's initialisers; liblsl's only set up its globals.
        let library = unsafe { libloading::Library::new(path) }
            .map_err(|e| LslError::Load { path: path.to_owned(), message: e.to_string() })?;
        macro_rules! function {
            ($name:literal) => {{
                // SAFETY: the type is the function's C signature in liblsl 1.16+'s headers.
                let symbol = unsafe { library.get($name) }.map_err(|e| LslError::Load {
                    path: path.to_owned(),
                    message: format!("{} is missing ({e}): is this liblsl 1.16 or newer?", $name),
                })?;
                *symbol
            }};
        }
        Ok(Self {
            library_version: function!("lsl_library_version"),
            local_clock: function!("lsl_local_clock"),
            set_config_content: function!("lsl_set_config_content"),
            set_config_filename: function!("lsl_set_config_filename"),
            create_streaminfo: function!("lsl_create_streaminfo"),
            destroy_streaminfo: function!("lsl_destroy_streaminfo"),
            get_desc: function!("lsl_get_desc"),
            append_child: function!("lsl_append_child"),
            append_child_value: function!("lsl_append_child_value"),
            create_outlet: function!("lsl_create_outlet"),
            destroy_outlet: function!("lsl_destroy_outlet"),
            push_sample_ftp: function!("lsl_push_sample_ftp"),
            push_sample_strtp: function!("lsl_push_sample_strtp"),
            have_consumers: function!("lsl_have_consumers"),
            last_error: function!("lsl_last_error"),
            _library: library,
        })
    }

    /// `lsl_library_version`: major * 100 + minor.
    pub(crate) fn library_version(&self) -> i32 {
        // SAFETY: no arguments, no state.
        unsafe { (self.library_version)() }
    }

    /// `lsl_local_clock`: seconds on LSL's clock.
    pub(crate) fn local_clock(&self) -> f64 {
        // SAFETY: no arguments.
        unsafe { (self.local_clock)() }
    }

    /// `lsl_set_config_content` (before any other call but the version).
    pub(crate) fn set_config_content(&self, content: &CStr) {
        // SAFETY: liblsl copies the string.
        unsafe { (self.set_config_content)(content.as_ptr()) }
    }

    /// `lsl_set_config_filename` (before any other call but the version).
    pub(crate) fn set_config_filename(&self, path: &CStr) {
        // SAFETY: liblsl copies the string.
        unsafe { (self.set_config_filename)(path.as_ptr()) }
    }

    fn last_error(&self) -> String {
        // SAFETY: a static, NUL-terminated buffer of liblsl's.
        let text = unsafe { (self.last_error)() };
        if text.is_null() {
            return "no detail".into();
        }
        // SAFETY: non-null and NUL-terminated, as above.
        unsafe { CStr::from_ptr(text) }.to_string_lossy().into_owned()
    }
}

/// A stream's description being filled in (`lsl_streaminfo`), destroyed on drop.
pub(crate) struct RawInfo<'a> {
    api: &'a Api,
    handle: Handle,
}

impl<'a> RawInfo<'a> {
    pub(crate) fn new(
        api: &'a Api,
        name: &CStr,
        kind: &CStr,
        channels: i32,
        rate_hz: f64,
        format: i32,
        source_id: &CStr,
    ) -> Result<Self, LslError> {
        // SAFETY: valid C strings; liblsl copies them.
        let handle = unsafe {
            (api.create_streaminfo)(name.as_ptr(), kind.as_ptr(), channels, rate_hz, format, source_id.as_ptr())
        };
        if handle.is_null() {
            return Err(LslError::Call { call: "lsl_create_streaminfo", message: api.last_error() });
        }
        Ok(Self { api, handle })
    }

    /// The `<desc>` element.
    pub(crate) fn desc(&self) -> RawXml<'_> {
        // SAFETY: a live info; the element lives as long as it.
        RawXml { api: self.api, handle: unsafe { (self.api.get_desc)(self.handle) }, _info: self }
    }

    /// An outlet for this stream (liblsl copies the info).
    pub(crate) fn outlet(&self, api: &Arc<Api>, max_buffered_secs: i32) -> Result<RawOutlet, LslError> {
        // SAFETY: a live info; chunk size 0 is the default.
        let handle = unsafe { (self.api.create_outlet)(self.handle, 0, max_buffered_secs) };
        if handle.is_null() {
            return Err(LslError::Call { call: "lsl_create_outlet", message: self.api.last_error() });
        }
        Ok(RawOutlet { api: Arc::clone(api), handle })
    }
}

impl Drop for RawInfo<'_> {
    fn drop(&mut self) {
        // SAFETY: created by lsl_create_streaminfo, destroyed once.
        unsafe { (self.api.destroy_streaminfo)(self.handle) }
    }
}

/// An element of a stream's XML description (`lsl_xml_ptr`), valid while its info lives.
pub(crate) struct RawXml<'a> {
    api: &'a Api,
    handle: Handle,
    _info: &'a RawInfo<'a>,
}

impl RawXml<'_> {
    /// Appends `<name/>` and returns it.
    pub(crate) fn append_child(&self, name: &CStr) -> Self {
        // SAFETY: a live element; liblsl copies the name.
        let handle = unsafe { (self.api.append_child)(self.handle, name.as_ptr()) };
        Self { api: self.api, handle, _info: self._info }
    }

    /// Appends `<name>value</name>`.
    pub(crate) fn append_value(&self, name: &CStr, value: &CStr) {
        // SAFETY: as above.
        unsafe { (self.api.append_child_value)(self.handle, name.as_ptr(), value.as_ptr()) };
    }
}

/// An outlet (`lsl_outlet`), destroyed on drop (its consumers see the stream end).
pub(crate) struct RawOutlet {
    api: Arc<Api>,
    handle: Handle,
}

// An outlet is safe to push to from any thread (liblsl's documentation).
unsafe impl Send for RawOutlet {}
unsafe impl Sync for RawOutlet {}

impl RawOutlet {
    /// Pushes one float sample of exactly the stream's channel count (checked by the caller).
    pub(crate) fn push_f32(&self, sample: &[f32], timestamp: f64) -> Result<(), LslError> {
        // SAFETY: `sample` holds the outlet's channel count of floats; liblsl copies them.
        let code = unsafe { (self.api.push_sample_ftp)(self.handle, sample.as_ptr(), timestamp, 1) };
        self.check(code, "lsl_push_sample_ftp")
    }

    /// Pushes one string sample of exactly the stream's channel count (checked by the caller).
    pub(crate) fn push_strings(&self, sample: &[CString], timestamp: f64) -> Result<(), LslError> {
        let pointers: Vec<*const c_char> = sample.iter().map(|s| s.as_ptr()).collect();
        // SAFETY: as many valid C strings as channels; liblsl copies them.
        let code = unsafe { (self.api.push_sample_strtp)(self.handle, pointers.as_ptr(), timestamp, 1) };
        self.check(code, "lsl_push_sample_strtp")
    }

    /// Whether an inlet is connected.
    pub(crate) fn have_consumers(&self) -> bool {
        // SAFETY: a live outlet.
        unsafe { (self.api.have_consumers)(self.handle) > 0 }
    }

    fn check(&self, code: i32, call: &'static str) -> Result<(), LslError> {
        if code < 0 {
            Err(LslError::Call { call, message: format!("error code {code}: {}", self.api.last_error()) })
        } else {
            Ok(())
        }
    }
}

impl Drop for RawOutlet {
    fn drop(&mut self) {
        // SAFETY: created by lsl_create_outlet, destroyed once.
        unsafe { (self.api.destroy_outlet)(self.handle) }
    }
}
