//! Compiles `proto/cpl.proto` into Rust when the `grpc` feature is on.
//!
//! protox parses the file in-process, so the build needs no system
//! `protoc`. Besides the generated code, the encoded file descriptor set is
//! written to `OUT_DIR/cpl_descriptor.bin` for the server's reflection
//! service. Without the feature this does nothing.

fn main() {
    // Without it cargo would rerun this on any change in the package.
    println!("cargo:rerun-if-changed=build.rs");
    #[cfg(feature = "grpc")]
    if let Err(e) = grpc::compile() {
        // A build script reports failure by panicking; say what and where.
        panic!("compiling ../proto/cpl.proto: {e}");
    }
}

#[cfg(feature = "grpc")]
mod grpc {
    use std::path::PathBuf;

    const PROTO: &str = "../proto/cpl.proto";
    const INCLUDE: &str = "../proto";

    pub fn compile() -> Result<(), Box<dyn std::error::Error>> {
        println!("cargo:rerun-if-changed={PROTO}");
        let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
        let mut compiler = protox::Compiler::new([INCLUDE])?;
        compiler.include_source_info(true).include_imports(true).open_file(PROTO)?;
        std::fs::write(out_dir.join("cpl_descriptor.bin"), compiler.encode_file_descriptor_set())?;
        tonic_prost_build::configure()
            .build_client(true)
            .build_server(true)
            .emit_rerun_if_changed(false)
            .compile_fds(compiler.file_descriptor_set())?;
        Ok(())
    }
}
