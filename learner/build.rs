//! Makes `cusgail-learner` start without manual exports, and keep CUDA.
//!
//! - An rpath to the libtorch it was built against (torch-sys passes the
//!   directory as `DEP_TCH_LIBTORCH_LIB`), so no `LD_LIBRARY_PATH` is needed.
//! - `libtorch_cuda` linked with `--no-as-needed`: nothing in the binary calls
//!   into it directly, so as-needed linking would drop it and CUDA would never
//!   be available, even on a GPU machine with a CUDA-capable libtorch.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    for cuda in ["torch_cuda", "c10_cuda"] {
        if std::path::Path::new(&lib).join(format!("lib{cuda}.so")).exists() {
            println!("cargo:rustc-link-arg=-Wl,--push-state,--no-as-needed");
            println!("cargo:rustc-link-arg=-l{cuda}");
            println!("cargo:rustc-link-arg=-Wl,--pop-state");
        }
    }
}
