//! The real binary with `--backend wgpu` where no GPU driver can be opened (the Vulkan loader and
//! the EGL dispatcher, through which wgpu reaches OpenGL, pointed at driver lists that do not
//! exist): an error that names the adapter and what to install, not a panic from inside the
//! runtime at the first tensor.

use std::path::Path;
use std::process::Command;

#[test]
fn wgpu_without_a_driver_is_an_error_saying_what_to_install() {
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../maxv1-model/tests/fixtures/tiny");
    let out = Command::new(env!("CARGO_BIN_EXE_maxv1"))
        .args(["inspect", "--model", tiny.join("tied").to_str().unwrap()])
        .args(["--image", tiny.join("image.png").to_str().unwrap(), "--prompt", "drive", "--backend", "wgpu"])
        .env("VK_ICD_FILENAMES", "/nonexistent/maxv1-no-driver.json")
        .env("VK_DRIVER_FILES", "/nonexistent/maxv1-no-driver.json")
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/maxv1-no-driver.json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("wgpu could not open the default adapter"), "{err}");
    assert!(err.contains("mesa-vulkan-drivers"), "{err}");
}
