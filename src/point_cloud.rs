//! The one point cloud type: positions with 8-bit colours (COLMAP `points3D`, a coloured PLY, the
//! points of a reconstruction or of VGGT's depth maps).

/// Points with colours.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f32; 3]>,
    /// 8-bit sRGB colours, one per position.
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Moves the points of `other` (with their colours) to the end of this cloud.
    pub fn append(&mut self, other: PointCloud) {
        self.positions.extend(other.positions);
        self.colors.extend(other.colors);
    }
}
