//! The built browser client (`web_dir`, made by `scripts/build-web.sh`) served as static files
//! at `/`: content types by extension, no path outside the directory, and a clear 404 when the
//! client has not been built; and the study's scene files (`scenes_dir`) at `/scenes/`, read
//! from disk on every request so a lab's edits apply at once.

use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use axum::extract::{Path as UrlPath, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use tracing::warn;

use super::{App, HttpError};

/// `GET /`: the client's `index.html`.
pub(super) async fn index(State(app): State<Arc<App>>) -> Response {
    file(&app.config.web_dir, "index.html").await
}

/// `GET /{*path}`: one file under the web directory.
pub(super) async fn asset(State(app): State<Arc<App>>, UrlPath(path): UrlPath<String>) -> Response {
    file(&app.config.web_dir, &path).await
}

/// `GET /scenes/{*path}`: one scene file (or the task list) as it is on disk.
pub(super) async fn scene(State(app): State<Arc<App>>, UrlPath(path): UrlPath<String>) -> Response {
    if !app.config.scenes_dir.is_dir() {
        return missing_scenes(&app.config.scenes_dir);
    }
    file(&app.config.scenes_dir, &path).await
}

/// `GET /scenes/`: the JSON file names in the scenes directory, sorted.
pub(super) async fn scene_list(State(app): State<Arc<App>>) -> Response {
    let dir = app.config.scenes_dir.clone();
    let listed = tokio::task::spawn_blocking(move || -> std::io::Result<Vec<String>> {
        let mut names: Vec<String> = std::fs::read_dir(&dir)?
            .filter_map(Result::ok)
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.ends_with(".json"))
            .collect();
        names.sort();
        Ok(names)
    })
    .await;
    match listed {
        Ok(Ok(names)) => {
            let body = serde_json::json!({ "scenes": names }).to_string();
            ([(header::CONTENT_TYPE, "application/json"), (header::CACHE_CONTROL, "no-cache")], body).into_response()
        }
        _ => missing_scenes(&app.config.scenes_dir),
    }
}

fn missing_scenes(dir: &Path) -> Response {
    let message = format!(
        "no scenes: {} is not a readable directory; set scenes_dir (or --scenes-dir) to the study's scene folder\n",
        dir.display()
    );
    (StatusCode::NOT_FOUND, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], message).into_response()
}

/// The web directory's file at the URL path `path` (already percent-decoded), or why not.
async fn file(web_dir: &Path, path: &str) -> Response {
    if !web_dir.is_dir() {
        return missing_client(web_dir);
    }
    let Some(relative) = safe_relative(path) else {
        return not_found(path);
    };
    let mut full = web_dir.join(relative);
    if full.is_dir() {
        full.push("index.html");
    }
    let read = {
        let full = full.clone();
        tokio::task::spawn_blocking(move || std::fs::read(full)).await
    };
    match read {
        Ok(Ok(bytes)) => {
            ([(header::CONTENT_TYPE, content_type(&full)), (header::CACHE_CONTROL, "no-cache")], bytes).into_response()
        }
        Ok(Err(e)) if e.kind() == std::io::ErrorKind::NotFound => not_found(path),
        Ok(Err(e)) => {
            warn!("cannot read {}: {e}", full.display());
            HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("cannot read /{path}")).into_response()
        }
        Err(e) => {
            HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("cannot read /{path}: {e}")).into_response()
        }
    }
}

/// The path as plain names below the web directory; `None` for `..`, absolute paths, drive
/// prefixes, backslashes or NUL (anything that could leave the directory).
fn safe_relative(path: &str) -> Option<PathBuf> {
    if path.contains(['\\', '\0']) {
        return None;
    }
    let mut relative = PathBuf::new();
    for component in Path::new(path).components() {
        match component {
            Component::Normal(name) => relative.push(name),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => return None,
        }
    }
    Some(relative)
}

fn not_found(path: &str) -> Response {
    HttpError::new(StatusCode::NOT_FOUND, format!("/{path} not found")).into_response()
}

fn missing_client(web_dir: &Path) -> Response {
    let message = format!(
        "the web client is not built: {} does not exist. Run `bash scripts/setup.sh` (or \
         `bash scripts/build-web.sh`) in the repository, or point web_dir at the built client.\n",
        web_dir.display()
    );
    (StatusCode::NOT_FOUND, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], message).into_response()
}

/// The `Content-Type` for a file, by its extension.
fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("html") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("wasm") => "application/wasm",
        Some("json" | "map") => "application/json",
        Some("svg") => "image/svg+xml",
        Some("png") => "image/png",
        Some("ico") => "image/x-icon",
        Some("txt" | "md") => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_that_could_leave_the_directory_are_refused() {
        assert_eq!(safe_relative("pkg/touchwalker_web.js"), Some(PathBuf::from("pkg/touchwalker_web.js")));
        assert_eq!(safe_relative("./a/./b.css"), Some(PathBuf::from("a/b.css")));
        for bad in ["../secret", "a/../../b", "/etc/passwd", "a\\..\\b", "a\0b"] {
            assert_eq!(safe_relative(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn content_types_follow_the_extension() {
        assert_eq!(content_type(Path::new("pkg/x_bg.wasm")), "application/wasm");
        assert_eq!(content_type(Path::new("main.JS")), "text/javascript; charset=utf-8");
        assert_eq!(content_type(Path::new("index.html")), "text/html; charset=utf-8");
        assert_eq!(content_type(Path::new("LICENSE")), "application/octet-stream");
    }
}
