//! How a kernel's WGSL is put together from the files in `shaders/`: [`compose`] concatenates the parts
//! and applies the few substitutions below, all driven by one [`Defs`]. A file that uses none of them is
//! plain WGSL; every composition the code can build is parsed and validated by naga in this module's
//! tests.
//!
//! Substitutions, in this order:
//! 1. Conditionals: the lines between `//@if NAME` and `//@else` (or `//@end`) are kept when the flag
//!    `NAME` of [`Defs`] is set, the lines between `//@else` and `//@end` when it is not. `NAME` is
//!    `subgroups` or `float_atomics`; conditionals do not nest.
//! 2. Lanes: each block between `//@lanes{` and its `//@}` is written once per subgroup lane
//!    ([`Defs::lanes`]) with `@k` replaced by the lane number, because `subgroupBroadcast` takes a
//!    constant lane. The block may hold `//@quads{` blocks (step 3 expands them).
//! 3. Quads: each line containing `@q`, and each block between `//@quads{` and `//@}`, is written once
//!    per pixel quad ([`Defs::tile`]) with `@q` replaced by the quad number, so every quad's state lives
//!    in its own registers. On the other lines `@QUADS` becomes the quad count, `@TILE` the tile's side
//!    and `@THREADS` the invocations per tile (its quads of 4 pixels / quads per invocation).
//!
//! A directive the [`Defs`] do not provide for (a `@q` with no quad count, an unknown flag, an unclosed
//! block) is a bug in a kernel and panics.

/// What a composition substitutes. [`Defs::PLAIN`] substitutes nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Defs {
    /// `//@if subgroups`: the subgroup builtins are enabled on the device.
    pub subgroups: bool,
    /// `//@if float_atomics`: gradients are added with native `atomic<f32>` adds (else a
    /// compare-exchange loop on `atomic<u32>`).
    pub float_atomics: bool,
    /// The tile and its pixel quads per rasterizer invocation, for `@q`, `//@quads{`, `@QUADS`, `@TILE`
    /// and `@THREADS`.
    pub tile: Option<TileQuads>,
    /// Subgroup lanes a `//@lanes{` block is repeated for.
    pub lanes: Option<u32>,
}

impl Defs {
    /// No substitutions: the parts are only concatenated.
    pub const PLAIN: Defs = Defs {
        subgroups: false,
        float_atomics: false,
        tile: None,
        lanes: None,
    };

    fn flag(&self, name: &str) -> bool {
        match name {
            "subgroups" => self.subgroups,
            "float_atomics" => self.float_atomics,
            _ => panic!("WGSL conditional on the unknown flag `{name}`"),
        }
    }
}

/// A tile of the rasterizer and how its pixels are shared out: each invocation owns `quads` columns of
/// 4 pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileQuads {
    /// The tile's side in pixels (a multiple of 4).
    pub side: u32,
    /// Pixel quads per invocation; divides the tile's `side² / 4`.
    pub quads: u32,
}

impl TileQuads {
    /// Invocations per tile.
    pub fn threads(self) -> u32 {
        self.side * self.side / 4 / self.quads
    }
}

/// The WGSL of `parts`, joined by newlines, with the substitutions of the [module doc](self).
pub fn compose(parts: &[&str], defs: &Defs) -> String {
    let source = parts.join("\n");
    let source = keep_conditionals(&source, defs);
    let source = match defs.lanes {
        Some(lanes) => expand_lanes(&source, lanes),
        None => {
            assert!(
                !source.contains("//@lanes{"),
                "a //@lanes{{ block without a lane count"
            );
            source
        }
    };
    match defs.tile {
        Some(tile) => expand_quads(&source, tile),
        None => {
            assert!(
                !["@q", "//@quads{", "@QUADS", "@TILE", "@THREADS"]
                    .iter()
                    .any(|d| source.contains(d)),
                "a per-quad directive without a quad count"
            );
            source
        }
    }
}

/// Step 1: `//@if NAME` / `//@else` / `//@end`.
fn keep_conditionals(source: &str, defs: &Defs) -> String {
    let mut out = String::with_capacity(source.len());
    // Inside a conditional: whether its current branch is kept.
    let mut keep: Option<bool> = None;
    for line in source.split_inclusive('\n') {
        let t = line.trim();
        if let Some(name) = t.strip_prefix("//@if ") {
            assert!(keep.is_none(), "nested //@if {name}");
            keep = Some(defs.flag(name.trim()));
        } else if t == "//@else" {
            keep = Some(!keep.expect("//@else outside //@if"));
        } else if t == "//@end" {
            assert!(keep.take().is_some(), "//@end outside //@if");
        } else if keep != Some(false) {
            out.push_str(line);
        }
    }
    assert!(keep.is_none(), "an //@if without //@end");
    out
}

/// Step 2: each `//@lanes{` … `//@}` block once per lane, `@k` the lane.
fn expand_lanes(source: &str, lanes: u32) -> String {
    let mut out = String::new();
    let mut block: Option<(Vec<&str>, u32)> = None;
    for line in source.lines() {
        let t = line.trim();
        match block.as_mut() {
            None if t == "//@lanes{" => block = Some((Vec::new(), 0)),
            None => {
                out.push_str(line);
                out.push('\n');
            }
            Some((lines, depth)) => {
                if t == "//@}" && *depth == 0 {
                    for k in 0..lanes {
                        for l in lines.iter() {
                            out.push_str(&l.replace("@k", &k.to_string()));
                            out.push('\n');
                        }
                    }
                    block = None;
                } else {
                    if t == "//@quads{" {
                        *depth += 1;
                    } else if t == "//@}" {
                        *depth -= 1;
                    }
                    lines.push(line);
                }
            }
        }
    }
    assert!(block.is_none(), "a //@lanes{{ block without its //@}}");
    out
}

/// Step 3: `@q` lines and `//@quads{` … `//@}` blocks once per quad; `@QUADS`, `@TILE`, `@THREADS`.
fn expand_quads(source: &str, tile: TileQuads) -> String {
    let quads = tile.quads;
    let mut out = String::new();
    let mut block: Option<Vec<&str>> = None;
    let repeat = |out: &mut String, lines: &[&str]| {
        for q in 0..quads {
            for line in lines {
                out.push_str(&line.replace("@q", &q.to_string()));
                out.push('\n');
            }
        }
    };
    for line in source.lines() {
        match (line.trim(), block.as_mut()) {
            ("//@quads{", None) => block = Some(Vec::new()),
            ("//@}", Some(lines)) => {
                let lines = std::mem::take(lines);
                repeat(&mut out, &lines);
                block = None;
            }
            (_, Some(lines)) => lines.push(line),
            _ if line.contains("@q") => repeat(&mut out, &[line]),
            _ => {
                out.push_str(
                    &line
                        .replace("@QUADS", &quads.to_string())
                        .replace("@TILE", &tile.side.to_string())
                        .replace("@THREADS", &tile.threads().to_string()),
                );
                out.push('\n');
            }
        }
    }
    assert!(block.is_none(), "a //@quads{{ block without its //@}}");
    out
}

/// A `#[repr(C)]` struct whose bytes a kernel reads as the WGSL struct of the same name and field names
/// (declared with [`wgsl_struct!`](crate::wgsl_struct)); the tests compare the two layouts.
pub trait WgslStruct: bytemuck::Pod {
    /// The struct's name, in Rust and in WGSL.
    const NAME: &'static str;
    /// Each field's name and byte offset, in declaration order.
    fn fields() -> Vec<(&'static str, usize)>;
}

/// Declares a `#[repr(C)]`, `Pod` struct mirrored by a WGSL struct of the same name and field names, and
/// implements [`WgslStruct`] for it. Padding is written out as named `_pad…` fields on both sides.
#[macro_export]
macro_rules! wgsl_struct {
    ($(#[$meta:meta])* $vis:vis struct $name:ident {
        $($(#[$field_meta:meta])* $field_vis:vis $field:ident: $ty:ty),* $(,)?
    }) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name {
            $($(#[$field_meta])* $field_vis $field: $ty),*
        }

        impl $crate::gpu::wgsl::WgslStruct for $name {
            const NAME: &'static str = stringify!($name);
            fn fields() -> Vec<(&'static str, usize)> {
                vec![$((stringify!($field), std::mem::offset_of!($name, $field))),*]
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::KernelSource;
    use crate::render::rasterizer::kernels::{self as rasterizer, RasterizerVariant};

    /// Every kernel the code can build, each variant of each.
    fn every_kernel() -> Vec<KernelSource> {
        let mut all = Vec::new();
        for variant in RasterizerVariant::all() {
            all.extend(rasterizer::kernel_sources(variant));
        }
        all.extend(crate::render::sort::kernel_sources());
        all.extend(crate::render::prefix_sum::kernel_sources());
        all.extend(crate::train::mcmc::kernel_sources());
        all.extend(crate::train::adam::kernel_sources());
        all.extend(crate::train::loss::kernel_sources());
        all
    }

    /// Parses and validates `kernel` with only the capabilities its defs claim from the device, and
    /// checks that its entry point is a compute shader.
    fn validated(kernel: &KernelSource) -> naga::Module {
        use naga::valid::{Capabilities, ShaderStages, SubgroupOperationSet, ValidationFlags, Validator};
        let what = format!("{} ({:?})", kernel.label, kernel.defs);
        let module = naga::front::wgsl::parse_str(&kernel.wgsl)
            .unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&kernel.wgsl)));
        let mut capabilities = Capabilities::empty();
        capabilities.set(Capabilities::SUBGROUP, kernel.defs.subgroups);
        capabilities.set(Capabilities::SHADER_FLOAT32_ATOMIC, kernel.defs.float_atomics);
        let mut validator = Validator::new(ValidationFlags::all(), capabilities);
        if kernel.defs.subgroups {
            validator
                .subgroup_stages(ShaderStages::COMPUTE)
                .subgroup_operations(SubgroupOperationSet::all());
        }
        validator
            .validate(&module)
            .unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&kernel.wgsl)));
        assert!(
            module
                .entry_points
                .iter()
                .any(|e| e.name == kernel.entry && e.stage == naga::ShaderStage::Compute),
            "{what} has no compute entry point `{}`",
            kernel.entry
        );
        module
    }

    #[test]
    fn every_composed_kernel_is_valid_wgsl() {
        let all = every_kernel();
        // 48 rasterizer variants (3 stagings, 2 tile sizes, 4 quad counts, 2 atomics) of 8 kernels, and
        // the sort, scan, MCMC, Adam and loss kernels.
        assert_eq!(all.len(), 48 * 8 + 2 + 2 + 3 + 1 + 5);
        for kernel in &all {
            validated(kernel);
        }
    }

    /// The WGSL struct `T::NAME` in `kernel`, bound by one of its storage variables: its size and each
    /// member's name and offset.
    fn wgsl_layout<T: WgslStruct>(kernel: &KernelSource) -> (usize, Vec<(String, usize)>) {
        let module = validated(kernel);
        let (handle, ty) = module
            .types
            .iter()
            .find(|(_, ty)| ty.name.as_deref() == Some(T::NAME))
            .unwrap_or_else(|| panic!("{} declares no struct {}", kernel.label, T::NAME));
        assert!(
            module
                .global_variables
                .iter()
                .any(|(_, var)| var.ty == handle && matches!(var.space, naga::AddressSpace::Storage { .. })),
            "{} binds no {} buffer",
            kernel.label,
            T::NAME
        );
        match &ty.inner {
            naga::TypeInner::Struct { members, span } => (
                *span as usize,
                members
                    .iter()
                    .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
                    .collect(),
            ),
            other => panic!("{} is not a struct: {other:?}", T::NAME),
        }
    }

    fn assert_same_layout<T: WgslStruct>(kernel: &KernelSource) {
        let (size, members) = wgsl_layout::<T>(kernel);
        let rust: Vec<(String, usize)> = T::fields()
            .into_iter()
            .map(|(name, offset)| (name.to_string(), offset))
            .collect();
        assert_eq!(
            (std::mem::size_of::<T>(), rust),
            (size, members),
            "{}: Rust (size, fields) against WGSL",
            T::NAME
        );
    }

    #[test]
    fn host_structs_match_their_wgsl_layout() {
        use crate::render::prefix_sum::ScanParams;
        use crate::render::rasterizer::kernels::{BackwardParams, RenderUniforms};
        use crate::render::sort::SortParams;
        use crate::train::adam::AdamUniforms;
        use crate::train::loss::LossParams;
        use crate::train::mcmc::{NoiseUniforms, RegulariseUniforms, RowUniforms};

        let variant = RasterizerVariant::all()[0];
        let [
            project_forward,
            gather_counts,
            emit_intersections,
            tile_ranges,
            rasterize,
            rasterize_backward,
            project_backward,
            reduce_camera_grads,
        ] = rasterizer::kernel_sources(variant);
        for kernel in [
            &project_forward,
            &gather_counts,
            &emit_intersections,
            &tile_ranges,
            &rasterize,
            &rasterize_backward,
            &project_backward,
            &reduce_camera_grads,
        ] {
            assert_same_layout::<RenderUniforms>(kernel);
        }
        assert_same_layout::<BackwardParams>(&rasterize_backward);
        for kernel in crate::render::sort::kernel_sources() {
            assert_same_layout::<SortParams>(&kernel);
        }
        for kernel in crate::render::prefix_sum::kernel_sources() {
            assert_same_layout::<ScanParams>(&kernel);
        }
        let [noise, regularise, rows] = crate::train::mcmc::kernel_sources();
        assert_same_layout::<NoiseUniforms>(&noise);
        assert_same_layout::<RegulariseUniforms>(&regularise);
        assert_same_layout::<RowUniforms>(&rows);
        let [adam] = crate::train::adam::kernel_sources();
        assert_same_layout::<AdamUniforms>(&adam);
        for kernel in crate::train::loss::kernel_sources() {
            assert_same_layout::<LossParams>(&kernel);
        }
    }

    #[test]
    fn compose_substitutes_as_documented() {
        let source = "a\n//@if subgroups\nb\n//@else\nc\n//@end\nx_@q\n@QUADS + @THREADS @TILE\n//@lanes{\nl@k y_@q\n//@}\n";
        let defs = Defs {
            subgroups: true,
            float_atomics: false,
            tile: Some(TileQuads { side: 16, quads: 2 }),
            lanes: Some(2),
        };
        assert_eq!(
            compose(&["p", source], &defs),
            "p\na\nb\nx_0\nx_1\n2 + 32 16\nl0 y_0\nl0 y_1\nl1 y_0\nl1 y_1\n"
        );
        let small = Defs {
            tile: Some(TileQuads { side: 8, quads: 2 }),
            ..defs
        };
        assert!(compose(&[source], &small).contains("\n2 + 8 8\n"));
        let plain = "a\n//@if float_atomics\nb\n//@else\nc\n//@end\nd";
        assert_eq!(compose(&[plain], &Defs::PLAIN), "a\nc\nd");
    }

    #[test]
    #[should_panic(expected = "per-quad directive")]
    fn compose_refuses_a_quad_directive_without_quads() {
        compose(&["var x_@q = 0;"], &Defs::PLAIN);
    }
}
