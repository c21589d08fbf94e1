//! Every `.wgsl` file parses and validates with naga (no adapter needed), every shader file on
//! disk is registered, and every registered family is validated as the GPU will see it.

use std::path::Path;

fn validate(name: &str, src: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: WGSL parse error:\n{}", e.emit_to_string(src)));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::default(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: naga validation error:\n{}", e.emit_to_string(src)));
    module
}

#[test]
fn every_registered_shader_validates_with_naga() {
    for (stem, parts) in ac2c_gpu::gpu::shaders::SHADERS {
        let src = parts.concat();
        let m = validate(stem, &src);
        eprintln!("{stem}: {} entry points", m.entry_points.len());
    }
    validate("lib/rng", ac2c_gpu::gpu::shaders::LIB_RNG);
}

#[test]
fn every_shader_file_is_registered() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for e in std::fs::read_dir(&dir).expect("shaders/ exists") {
        let p = e.expect("dir entry").path();
        if p.extension().and_then(|x| x.to_str()) != Some("wgsl") {
            continue;
        }
        let stem = p
            .file_stem()
            .and_then(|s| s.to_str())
            .expect("utf-8 name")
            .to_string();
        assert!(
            ac2c_gpu::gpu::shaders::SHADERS
                .iter()
                .any(|(s, _)| *s == stem),
            "shaders/{stem}.wgsl is not registered in src/gpu/shaders.rs"
        );
    }
}
