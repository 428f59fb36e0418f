//! Road geometry of the synthetic world: reference polylines (the centre of the lane a car drives
//! in) sampled every [`DS`] metres, and a grid for Frenet look-ups of ground points.

/// Most road lines in one scene (ego road, straight-on stub, cross road).
pub const MAX_LINES: usize = 8;

/// Sampling step of the reference polylines (m).
pub const DS: f64 = 0.5;

/// One piece of road.
#[derive(Debug, Clone, Copy)]
pub enum Piece {
    /// Straight, length in metres.
    Straight(f64),
    /// Circular arc: radius (m) and signed angle (rad, positive = left).
    Arc(f64, f64),
}

/// A reference line: the centre of the right-hand lane in its direction of travel.
/// The road spans `d` in `[-lane_w / 2, 3 lane_w / 2]` (own lane, then the opposite lane on the left).
#[derive(Debug, Clone)]
pub struct RoadLine {
    /// Vertex positions (global x, y).
    pub xy: Vec<[f64; 2]>,
    /// Heading at each vertex (rad).
    pub heading: Vec<f64>,
    /// Curvature at each vertex (1/m, positive = left).
    pub curvature: Vec<f64>,
    /// Arc length of a stop line on this road (ego lane only), if any.
    pub stop_line: Option<f64>,
    /// `(cos, sin)` of each vertex's heading, computed once per line: every rendered ground pixel
    /// makes a Frenet look-up that needs them.
    axes: Vec<(f64, f64)>,
}

impl RoadLine {
    /// Builds a line from a start pose and pieces.
    pub fn from_pieces(start: [f64; 2], yaw: f64, pieces: &[Piece]) -> RoadLine {
        let mut line =
            RoadLine { xy: vec![start], heading: vec![yaw], curvature: vec![0.0], stop_line: None, axes: Vec::new() };
        let (mut x, mut y, mut h) = (start[0], start[1], yaw);
        for p in pieces {
            let (len, k) = match *p {
                Piece::Straight(l) => (l, 0.0),
                Piece::Arc(r, a) => (r * a.abs(), a.signum() / r),
            };
            let n = (len / DS).round().max(1.0) as usize;
            let step = len / n as f64;
            for _ in 0..n {
                // Exact integration of a constant-curvature step (midpoint heading).
                let hm = h + 0.5 * k * step;
                let chord = if k == 0.0 { step } else { 2.0 / k * (0.5 * k * step).sin() };
                x += chord * hm.cos();
                y += chord * hm.sin();
                h += k * step;
                line.xy.push([x, y]);
                line.heading.push(h);
                line.curvature.push(k);
            }
        }
        line.axes = line.heading.iter().map(|h| (h.cos(), h.sin())).collect();
        line
    }

    /// Length (m).
    pub fn length(&self) -> f64 {
        (self.xy.len() - 1) as f64 * DS
    }

    /// Position and heading at arc length `s` (clamped to the line).
    pub fn at(&self, s: f64) -> ([f64; 2], f64) {
        let f = (s / DS).clamp(0.0, (self.xy.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.xy.len() - 2);
        let t = f - i as f64;
        let (a, b) = (self.xy[i], self.xy[i + 1]);
        let h = self.heading[i] + t * (self.heading[i + 1] - self.heading[i]);
        ([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], h)
    }

    /// Smallest radius (m) over `[s, s + ahead]`.
    pub fn min_radius(&self, s: f64, ahead: f64) -> f64 {
        let i0 = (s / DS).max(0.0) as usize;
        let i1 = (((s + ahead) / DS) as usize).min(self.xy.len() - 1);
        let kmax = self.curvature[i0.min(i1)..=i1].iter().fold(0.0f64, |m, k| m.max(k.abs()));
        if kmax > 0.0 { 1.0 / kmax } else { f64::INFINITY }
    }

    /// The point at Frenet coordinates `(s, d)` (d to the left).
    pub fn frenet_to_xy(&self, s: f64, d: f64) -> ([f64; 2], f64) {
        let (p, h) = self.at(s);
        ([p[0] - d * h.sin(), p[1] + d * h.cos()], h)
    }
}

/// Uniform grid over the vertices of several lines, for nearest-vertex queries: a dense array of
/// cells over the lines' bounding box, since every rendered ground pixel makes a look-up.
#[derive(Debug)]
pub struct RoadGrid {
    cell: f64,
    reach: f64,
    /// Cell coordinates (x, y) of `cells[0]`.
    origin: (i64, i64),
    /// Cells along y: `cells[i * rows + j]` is cell `origin + (i, j)`.
    rows: usize,
    cells: Vec<Vec<Vertex>>,
}

/// A vertex indexed in a cell, its position beside it (one memory read per candidate). A
/// cell's vertices are grouped by line and, within a line, nearest to the cell first, so that
/// a look-up stops reading a line once no vertex left can be nearer than the best so far.
#[derive(Debug, Clone, Copy)]
struct Vertex {
    line: u16,
    index: u32,
    xy: [f64; 2],
    /// Squared distance from the vertex to the cell (0 inside it): no point of the cell is nearer.
    gap2: f64,
    /// Where the cell's next line starts.
    line_end: u32,
}

/// The grid cell holding `p`.
fn cell_key(p: [f64; 2], cell: f64) -> (i64, i64) {
    (super::floor_i64(p[0] / cell), super::floor_i64(p[1] / cell))
}

impl RoadGrid {
    /// Indexes every vertex of `lines` (at most [`MAX_LINES`]) into the cells within `reach` metres of it.
    pub fn new(lines: &[RoadLine], reach: f64) -> RoadGrid {
        assert!(lines.len() <= MAX_LINES, "the synthetic world builds at most {MAX_LINES} road lines");
        let cell = 4.0;
        let r = (reach / cell).ceil() as i64;
        let indexed = || {
            lines
                .iter()
                .enumerate()
                .flat_map(|(li, l)| l.xy.iter().enumerate().step_by(2).map(move |(vi, p)| (li, vi, p)))
        };
        let (mut lo, mut hi) = ((i64::MAX, i64::MAX), (i64::MIN, i64::MIN));
        for (_, _, p) in indexed() {
            let (cx, cy) = cell_key(*p, cell);
            lo = (lo.0.min(cx - r), lo.1.min(cy - r));
            hi = (hi.0.max(cx + r), hi.1.max(cy + r));
        }
        let (cols, rows) = if lo.0 > hi.0 { (0, 0) } else { ((hi.0 - lo.0 + 1) as usize, (hi.1 - lo.1 + 1) as usize) };
        let mut cells = vec![Vec::new(); cols * rows];
        // A vertex goes into the cells it is within `reach` of (a hundredth of a metre spare): a
        // vertex farther from every point of a cell can never be the one `frenet` keeps there.
        let gap = |v: f64, c: i64| (c as f64 * cell - v).max(v - (c + 1) as f64 * cell).max(0.0);
        for (li, vi, p) in indexed() {
            let (cx, cy) = cell_key(*p, cell);
            for dx in -r..=r {
                for dy in -r..=r {
                    let (gx, gy) = (gap(p[0], cx + dx), gap(p[1], cy + dy));
                    if gx * gx + gy * gy > (reach + 0.01) * (reach + 0.01) {
                        continue;
                    }
                    let (i, j) = ((cx + dx - lo.0) as usize, (cy + dy - lo.1) as usize);
                    let v = Vertex { line: li as u16, index: vi as u32, xy: *p, gap2: gx * gx + gy * gy, line_end: 0 };
                    cells[i * rows + j].push(v);
                }
            }
        }
        for c in &mut cells {
            c.sort_by(|a, b| a.line.cmp(&b.line).then(a.gap2.total_cmp(&b.gap2)).then(a.index.cmp(&b.index)));
            let mut end = c.len();
            for k in (0..c.len()).rev() {
                if k + 1 < c.len() && c[k + 1].line != c[k].line {
                    end = k + 1;
                }
                c[k].line_end = end as u32;
            }
        }
        RoadGrid { cell, reach, origin: lo, rows, cells }
    }

    /// The vertices indexed in the cell holding `p` (none outside the grid).
    fn cell_of(&self, p: [f64; 2]) -> &[Vertex] {
        let (cx, cy) = cell_key(p, self.cell);
        let (i, j) = (cx - self.origin.0, cy - self.origin.1);
        if i < 0 || j < 0 || j as usize >= self.rows {
            return &[];
        }
        self.cells.get(i as usize * self.rows + j as usize).map_or(&[], Vec::as_slice)
    }

    /// For each line near `p`: `(line, s, d)` of `p` relative to that line's nearest vertex.
    pub fn frenet(&self, lines: &[RoadLine], p: [f64; 2], out: &mut Vec<(usize, f64, f64)>) {
        out.clear();
        let cands = self.cell_of(p);
        // Nearest candidate vertex per line, the first in the line's order on a tie.
        let mut best = [(f64::INFINITY, 0u32); MAX_LINES];
        let mut k = 0;
        while let Some(v) = cands.get(k) {
            let b = &mut best[v.line as usize];
            // Every vertex left of this line is at least `gap2` away (up to rounding, for
            // which the margin is a billionth): none can be nearer than `b`, nor tie with it.
            if v.gap2 > b.0 * (1.0 + 1e-9) + 1e-12 {
                k = v.line_end as usize;
                continue;
            }
            let d2 = (v.xy[0] - p[0]).powi(2) + (v.xy[1] - p[1]).powi(2);
            if d2 < b.0 || (d2 == b.0 && v.index < b.1) {
                *b = (d2, v.index);
            }
            k += 1;
        }
        for (li, &(d2, vi)) in best.iter().enumerate() {
            if d2 > self.reach * self.reach {
                continue;
            }
            let l = &lines[li];
            // Refine with the neighbours skipped by the step of 2 in the index.
            let lo = (vi as usize).saturating_sub(1);
            let hi = (vi as usize + 1).min(l.xy.len() - 1);
            let vi = (lo..=hi)
                .min_by(|&a, &b| {
                    let da = (l.xy[a][0] - p[0]).powi(2) + (l.xy[a][1] - p[1]).powi(2);
                    let db = (l.xy[b][0] - p[0]).powi(2) + (l.xy[b][1] - p[1]).powi(2);
                    da.total_cmp(&db)
                })
                .unwrap_or(vi as usize);
            let (q, (cos, sin)) = (l.xy[vi], l.axes[vi]);
            let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
            let s = vi as f64 * DS + dx * cos + dy * sin;
            let d = -dx * sin + dy * cos;
            if s >= -1.0 && s <= l.length() + 1.0 {
                out.push((li, s, d));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_closes_on_its_radius() {
        let r = 20.0;
        let l = RoadLine::from_pieces([0.0, 0.0], 0.0, &[Piece::Arc(r, std::f64::consts::FRAC_PI_2)]);
        let end = *l.xy.last().unwrap();
        assert!((end[0] - r).abs() < 1e-9 && (end[1] - r).abs() < 1e-9, "{end:?}");
        assert!((l.length() - r * std::f64::consts::FRAC_PI_2).abs() < 0.3);
        assert!((l.min_radius(0.0, 5.0) - r).abs() < 1e-9);
    }

    #[test]
    fn frenet_round_trip() {
        let lines = vec![RoadLine::from_pieces([10.0, 5.0], 0.3, &[Piece::Straight(30.0), Piece::Arc(40.0, -0.8)])];
        let grid = RoadGrid::new(&lines, 12.0);
        let mut out = Vec::new();
        for (s, d) in [(5.0, 1.0), (35.0, -3.0), (50.0, 6.0)] {
            let (p, _) = lines[0].frenet_to_xy(s, d);
            grid.frenet(&lines, p, &mut out);
            let (_, s2, d2) = out[0];
            assert!((s2 - s).abs() < 0.05 && (d2 - d).abs() < 0.05, "{s} {d} -> {s2} {d2}");
        }
    }

    /// What `frenet` means, by brute force: per line, the first even-indexed vertex nearest to
    /// `p` if it is within `reach`, refined with its two neighbours.
    fn frenet_by_brute_force(lines: &[RoadLine], reach: f64, p: [f64; 2]) -> Vec<(usize, f64, f64)> {
        let d2 = |q: [f64; 2]| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
        let mut out = Vec::new();
        for (li, l) in lines.iter().enumerate() {
            let mut best = (f64::INFINITY, 0);
            for vi in (0..l.xy.len()).step_by(2) {
                if d2(l.xy[vi]) < best.0 {
                    best = (d2(l.xy[vi]), vi);
                }
            }
            if best.0 > reach * reach {
                continue;
            }
            let (lo, hi) = (best.1.saturating_sub(1), (best.1 + 1).min(l.xy.len() - 1));
            let vi = (lo..=hi).min_by(|&a, &b| d2(l.xy[a]).total_cmp(&d2(l.xy[b]))).unwrap();
            let (q, h) = (l.xy[vi], l.heading[vi]);
            let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
            let (s, d) = (vi as f64 * DS + dx * h.cos() + dy * h.sin(), -dx * h.sin() + dy * h.cos());
            if s >= -1.0 && s <= l.length() + 1.0 {
                out.push((li, s, d));
            }
        }
        out
    }

    #[test]
    fn frenet_equals_the_brute_force_search_bit_for_bit() {
        let lines = vec![
            RoadLine::from_pieces(
                [0.0, 0.0],
                0.2,
                &[Piece::Straight(40.0), Piece::Arc(25.0, 1.2), Piece::Straight(30.0)],
            ),
            RoadLine::from_pieces([30.0, -40.0], 1.7, &[Piece::Straight(90.0)]),
            RoadLine::from_pieces([-20.0, 35.0], -0.4, &[Piece::Arc(60.0, -0.9)]),
        ];
        let reach = 21.0;
        let grid = RoadGrid::new(&lines, reach);
        let (mut out, mut near) = (Vec::new(), 0);
        // Every 0.37 m over the lines' surroundings and beyond them, cell edges included.
        for i in 0..400 {
            for j in 0..400 {
                let p = [-60.0 + 0.37 * i as f64, -70.0 + 0.37 * j as f64];
                grid.frenet(&lines, p, &mut out);
                assert_eq!(out, frenet_by_brute_force(&lines, reach, p), "at {p:?}");
                near += usize::from(!out.is_empty());
            }
        }
        assert!(near > 40_000, "the points reach the roads ({near})");
    }
}
