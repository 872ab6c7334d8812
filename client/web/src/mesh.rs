//! The terrain as a small mesh for drawing: a rectilinear grid that keeps only the heightfield's
//! sample lines where the ground bends (flat and evenly sloped stretches become single cells),
//! plus one ring reaching far beyond the grid, where the ground keeps its edge heights. Software
//! renderers draw a few thousand triangles at display rate, a full 5 cm grid they do not.

use glam::Vec2;
use touchwalker_client::terrain::Terrain;

/// How far the mesh reaches beyond the heightfield's grid (m).
pub const FAR_REACH_M: f32 = 40.0;
/// Largest height error a dropped sample line may leave (m).
pub const TOLERANCE_M: f32 = 0.002;

/// A grid `xs_m` × `zs_m` with its heights.
#[derive(Clone, Debug, PartialEq)]
pub struct TerrainMesh {
    /// Grid lines along world x (m), increasing.
    pub xs_m: Vec<f32>,
    /// Grid lines along world z (m), increasing.
    pub zs_m: Vec<f32>,
    /// Height at each (x, z), row by row along x (m).
    pub heights_m: Vec<f32>,
}

impl TerrainMesh {
    /// The mesh of `terrain`, within [`TOLERANCE_M`] of its bilinear surface at every sample.
    pub fn new(terrain: &Terrain) -> Self {
        let (w, d) = (terrain.width, terrain.depth);
        let h = |ix: usize, iz: usize| terrain.heights_m()[iz * w + ix];
        let kept_x = kept_samples(w, d, h);
        let kept_z = kept_samples(d, w, |i, line| h(line, i));
        let axis = |origin: f32, kept: &[usize]| -> Vec<f32> {
            let grid: Vec<f32> = kept.iter().map(|&i| origin + i as f32 * terrain.cell_m).collect();
            let (first, last) = (grid.first().copied().unwrap_or(origin), grid.last().copied().unwrap_or(origin));
            [first - FAR_REACH_M].into_iter().chain(grid).chain([last + FAR_REACH_M]).collect()
        };
        let xs_m = axis(terrain.origin_m.x, &kept_x);
        let zs_m = axis(terrain.origin_m.y, &kept_z);
        let heights_m =
            zs_m.iter().flat_map(|&z| xs_m.iter().map(move |&x| terrain.height_at(Vec2::new(x, z)))).collect();
        Self { xs_m, zs_m, heights_m }
    }
}

/// Indices along an axis of `n` samples that a mesh must keep so that, on each of the `lines`
/// lines across it, every dropped sample lies within [`TOLERANCE_M`] of the straight line
/// between the kept samples around it. `height(i, line)` is sample `i` on line `line`.
fn kept_samples(n: usize, lines: usize, height: impl Fn(usize, usize) -> f32) -> Vec<usize> {
    if n <= 2 {
        return (0..n).collect();
    }
    let straight = |start: usize, end: usize| {
        (0..lines).all(|line| {
            let (a, b) = (height(start, line), height(end, line));
            (start + 1..end).all(|k| {
                let t = (k - start) as f32 / (end - start) as f32;
                (height(k, line) - (a + (b - a) * t)).abs() <= TOLERANCE_M
            })
        })
    };
    let mut kept = vec![0];
    let mut start = 0;
    for end in 2..n {
        if !straight(start, end) {
            start = end - 1;
            kept.push(start);
        }
    }
    kept.push(n - 1);
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_course_becomes_a_small_mesh_true_to_its_heights() {
        let terrain = Terrain::demo();
        let mesh = TerrainMesh::new(&terrain);
        let (nx, nz) = (mesh.xs_m.len(), mesh.zs_m.len());
        assert!(nx * nz < 10_000, "{nx} x {nz} vertices (the grid has {})", terrain.width * terrain.depth);
        assert!(mesh.xs_m.windows(2).all(|w| w[1] > w[0]) && mesh.zs_m.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(mesh.heights_m.len(), nx * nz);
        assert_eq!((mesh.xs_m[0], mesh.zs_m[nz - 1]), (-4.0 - FAR_REACH_M, 12.0 + FAR_REACH_M));
        // Every heightfield sample lies on the mesh's surface (bilinear within each cell).
        for iz in 0..terrain.depth {
            for ix in 0..terrain.width {
                let p = terrain.origin_m + Vec2::new(ix as f32, iz as f32) * terrain.cell_m;
                let want = terrain.height_at(p);
                let got = mesh_height(&mesh, p);
                assert!((got - want).abs() <= 2.0 * TOLERANCE_M, "at {p}: mesh {got} m, terrain {want} m");
            }
        }
    }

    /// The mesh's bilinear height at `p`.
    fn mesh_height(mesh: &TerrainMesh, p: Vec2) -> f32 {
        let cell = |lines: &[f32], v: f32| {
            let i = lines.partition_point(|&l| l <= v).clamp(1, lines.len() - 1) - 1;
            (i, ((v - lines[i]) / (lines[i + 1] - lines[i])).clamp(0.0, 1.0))
        };
        let ((ix, fx), (iz, fz)) = (cell(&mesh.xs_m, p.x), cell(&mesh.zs_m, p.y));
        let nx = mesh.xs_m.len();
        let h = |x: usize, z: usize| mesh.heights_m[z * nx + x];
        let near = h(ix, iz) + (h(ix + 1, iz) - h(ix, iz)) * fx;
        let far = h(ix, iz + 1) + (h(ix + 1, iz + 1) - h(ix, iz + 1)) * fx;
        near + (far - near) * fz
    }
}
