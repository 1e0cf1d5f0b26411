//! The segmentation seen from above: a grid on the ground ahead of the car, in the car's frame
//! (x forward from the car's centre, y to the left), each cell holding the class of the pixel
//! that sees it.
//!
//! The camera's mounting is known ([`sim::CameraConfig`]), so the pixel of each cell is
//! computed once per camera, and a frame's view is one table lookup per cell. An upright thing
//! (a car, a person) is smeared along the rays behind where it stands, so the nearest cell of
//! its class is where it meets the ground.

use sim::{CameraConfig, SegClass, SegFrame};

/// A cell's side, m.
pub const CELL_M: f32 = 0.25;
/// How far ahead the grid reaches from the car's centre, m.
pub const AHEAD_M: f32 = 24.0;
/// How far to each side, m.
pub const SIDE_M: f32 = 12.0;

const ROWS: usize = (AHEAD_M / CELL_M) as usize;
const COLS: usize = (2.0 * SIDE_M / CELL_M) as usize;
const UNSEEN: u32 = u32::MAX;

/// What a cell shows, as the pipeline needs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// Outside the camera's view.
    Unseen,
    /// Road surface or its markings: where a car may drive.
    Road,
    /// Sidewalk, building or anything else off the road.
    Off,
    /// A vehicle or a pedestrian.
    Obstacle,
}

impl Cell {
    fn of(class: u8) -> Cell {
        match SegClass::ALL.get(class as usize) {
            Some(SegClass::Road | SegClass::LaneMarking) => Cell::Road,
            Some(SegClass::Vehicle | SegClass::Pedestrian) => Cell::Obstacle,
            _ => Cell::Off,
        }
    }
}

/// Each ground cell's pixel, for one camera.
#[derive(Clone, Debug)]
pub struct Projection {
    width: usize,
    height: usize,
    pixel: Vec<u32>,
}

impl Projection {
    pub fn new(camera: &CameraConfig) -> Projection {
        let mut pixel = vec![UNSEEN; ROWS * COLS];
        for i in 0..ROWS {
            for j in 0..COLS {
                let (x, y) = BirdsEye::centre(i, j);
                let p = [x - camera.forward_m, y, -camera.height_m];
                if let Some((u, v)) = camera.project(p) {
                    let (u, v) = (u.floor(), v.floor());
                    let inside = u >= 0.0 && v >= 0.0;
                    if inside && (u as usize) < camera.width && (v as usize) < camera.height {
                        pixel[i * COLS + j] = v as u32 * camera.width as u32 + u as u32;
                    }
                }
            }
        }
        Projection {
            width: camera.width,
            height: camera.height,
            pixel,
        }
    }

    /// `seg` seen from above. `seg` must come from this projection's camera.
    pub fn view(&self, seg: &SegFrame) -> BirdsEye {
        assert_eq!(
            (seg.width, seg.height),
            (self.width, self.height),
            "a segmentation from another camera"
        );
        BirdsEye {
            cells: self
                .pixel
                .iter()
                .map(|&p| match p {
                    UNSEEN => Cell::Unseen,
                    p => Cell::of(seg.classes[p as usize]),
                })
                .collect(),
        }
    }
}

/// The ground ahead, cell by cell (see the module docs).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BirdsEye {
    cells: Vec<Cell>,
}

impl BirdsEye {
    pub const ROWS: usize = ROWS;
    pub const COLS: usize = COLS;

    /// The centre of cell (row `i`, column `j`) in the car's frame, m.
    pub fn centre(i: usize, j: usize) -> (f32, f32) {
        (
            (i as f32 + 0.5) * CELL_M,
            SIDE_M - (j as f32 + 0.5) * CELL_M,
        )
    }

    /// The cell at (x, y) in the car's frame, m ([`Cell::Unseen`] outside the grid).
    pub fn at(&self, x: f32, y: f32) -> Cell {
        let (i, j) = (x / CELL_M, (SIDE_M - y) / CELL_M);
        if i < 0.0 || j < 0.0 || i >= ROWS as f32 || j >= COLS as f32 {
            return Cell::Unseen;
        }
        self.cells[i as usize * COLS + j as usize]
    }

    /// Row `i` (x = its centre), columns from the left.
    pub fn row(&self, i: usize) -> &[Cell] {
        &self.cells[i * COLS..(i + 1) * COLS]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cell_sees_the_pixel_its_ground_point_projects_to() {
        let cam = CameraConfig::sized(128, 128);
        let proj = Projection::new(&cam);
        // Mark one pixel and find it again from above.
        let mut seg = SegFrame::new(128, 128);
        seg.classes.fill(SegClass::Sidewalk as u8);
        let (x, y) = BirdsEye::centre(32, 52);
        let (u, v) = cam.project([x - cam.forward_m, y, -cam.height_m]).unwrap();
        seg.classes[v as usize * 128 + u as usize] = SegClass::Road as u8;
        let view = proj.view(&seg);
        assert_eq!(view.at(x, y), Cell::Road);
        assert_eq!(view.at(x, y + 3.0), Cell::Off);
        // Beside the car, below the camera's view.
        assert_eq!(view.at(0.5, 0.0), Cell::Unseen);
    }
}
