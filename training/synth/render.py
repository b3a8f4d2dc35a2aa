"""Headless OpenGL rendering of the ground-truth geometry (moderngl, EGL).

One draw call per frame renders everything into two float32 RGBA targets (multiple render
targets): (camera-space position xyz, albedo) and (camera-space normal xyz, coverage).
The radial distance is the length of the interpolated camera-space position, not a value
reconstructed from the depth buffer, so it is exact to float precision on planar
triangles (the depth buffer only resolves visibility). The program, framebuffer and the
scene's vertex array are created once; a frame only sets one uniform.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from giga_tof_cl.errors import DeviceError

from .camera import Intrinsics

VALID_RANGE_M = (0.3, 10.0)  # DATA.md: ground-truth valid = finite geometry within 0.3-10 m
NEAR, FAR = 0.05, 100.0

_VERTEX_SHADER = """
#version 330
uniform mat4 world_to_camera;
uniform vec4 intrinsics;   // fx, fy, cx, cy
uniform vec2 size;         // width, height
in vec3 in_position;
in vec3 in_normal;
in vec4 in_material;
out vec3 p_cam;
out vec3 n_cam;
out vec3 p_world;
flat out vec4 material;
void main() {
    vec4 pc = world_to_camera * vec4(in_position, 1.0);
    p_cam = pc.xyz;
    n_cam = mat3(world_to_camera) * in_normal;
    p_world = in_position;
    material = in_material;
    // Pixel u (integer) has its centre at window x = u + 0.5, i.e. the projection
    // u = fx x / z + cx lands on pixel centres. Image row v = 0 is window row 0, so
    // framebuffer rows come back in image order without a flip.
    float z = pc.z;
    float x_ndc_w = 2.0 * (intrinsics.x * pc.x + (intrinsics.z + 0.5) * z) / size.x - z;
    float y_ndc_w = 2.0 * (intrinsics.y * pc.y + (intrinsics.w + 0.5) * z) / size.y - z;
    float z_ndc_w = z * (FAR + NEAR) / (FAR - NEAR) - 2.0 * FAR * NEAR / (FAR - NEAR);
    gl_Position = vec4(x_ndc_w, y_ndc_w, z_ndc_w, z);
}
"""

_FRAGMENT_SHADER = """
#version 330
in vec3 p_cam;
in vec3 n_cam;
in vec3 p_world;
flat in vec4 material;   // albedo a, albedo b, pattern id, pattern frequency (1/m)
layout(location = 0) out vec4 out_position_albedo;
layout(location = 1) out vec4 out_normal_coverage;

uint hash(uvec3 q) {
    uint h = q.x * 1597334677u ^ q.y * 3812015801u ^ q.z * 2798796415u;
    h = (h ^ (h >> 15)) * 2246822519u;
    return h ^ (h >> 13);
}
float lattice(ivec3 c) { return float(hash(uvec3(c + 4096)) & 0xffffu) / 65535.0; }
float value_noise(vec3 x) {
    ivec3 i = ivec3(floor(x));
    vec3 f = fract(x);
    f = f * f * (3.0 - 2.0 * f);
    float n000 = lattice(i), n100 = lattice(i + ivec3(1, 0, 0));
    float n010 = lattice(i + ivec3(0, 1, 0)), n110 = lattice(i + ivec3(1, 1, 0));
    float n001 = lattice(i + ivec3(0, 0, 1)), n101 = lattice(i + ivec3(1, 0, 1));
    float n011 = lattice(i + ivec3(0, 1, 1)), n111 = lattice(i + ivec3(1, 1, 1));
    return mix(mix(mix(n000, n100, f.x), mix(n010, n110, f.x), f.y),
               mix(mix(n001, n101, f.x), mix(n011, n111, f.x), f.y), f.z);
}
void main() {
    vec3 x = p_world * material.w;
    float t;
    int pattern = int(material.z + 0.5);
    if (pattern == 1) {          // checker
        ivec3 c = ivec3(floor(x));
        t = float((c.x + c.y + c.z) & 1);
    } else if (pattern == 2) {   // stripes
        t = step(0.5, fract(x.x + 0.7 * x.y + 0.3 * x.z));
    } else if (pattern == 3) {   // two octaves of value noise
        t = 0.65 * value_noise(x) + 0.35 * value_noise(2.7 * x + 17.0);
    } else {
        t = 0.0;
    }
    float albedo = clamp(mix(material.x, material.y, t), 0.05, 1.0);
    vec3 n = normalize(n_cam);
    if (dot(n, p_cam) > 0.0) n = -n;   // normals face the camera (rooms are seen from inside)
    out_position_albedo = vec4(p_cam, albedo);
    out_normal_coverage = vec4(n, 1.0);
}
"""


@dataclass
class GeometryFrame:
    """Per-pixel ground truth of one rendered view (H, W arrays, float32)."""

    radial: np.ndarray  # radial distance along the pixel ray, metres (0 where no geometry)
    points: np.ndarray  # (H, W, 3) camera-space position
    albedo: np.ndarray
    normal: np.ndarray  # (H, W, 3) camera-space unit normal facing the camera
    cos_incidence: np.ndarray  # cosine between normal and the direction back to the camera
    valid: np.ndarray  # bool: geometry within VALID_RANGE_M
    pose: np.ndarray  # (4, 4) camera-to-world


def create_context():
    """A headless OpenGL 3.3 context through EGL, or a DeviceError that says what to install."""
    try:
        import moderngl
    except ImportError as e:
        raise DeviceError("the synthetic generator needs moderngl: pip install 'giga-tof-cl[train]'") from e
    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:  # moderngl/glcontext raise plain Exceptions for a missing libEGL
        raise DeviceError(
            f"cannot create a headless OpenGL context through EGL ({e}); install the Debian "
            "packages libegl1 and libegl-mesa0 libgl1-mesa-dri (Mesa's llvmpipe renders on the CPU)"
        ) from e


class Renderer:
    """Renders a Scene from camera poses at fixed intrinsics. Reuse one instance for many
    frames and scenes; `close()` releases the GL objects."""

    def __init__(self, intrinsics: Intrinsics, ctx=None):
        self.intrinsics = intrinsics
        self.ctx = ctx or create_context()
        self._own_ctx = ctx is None
        size = (intrinsics.width, intrinsics.height)
        defines = f"#define NEAR {NEAR:.6f}\n#define FAR {FAR:.6f}\n"
        vs = _VERTEX_SHADER.replace("#version 330\n", "#version 330\n" + defines, 1)
        self.program = self.ctx.program(vertex_shader=vs, fragment_shader=_FRAGMENT_SHADER)
        self.program["intrinsics"].value = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.program["size"].value = size
        self._targets = [self.ctx.texture(size, 4, dtype="f4") for _ in range(2)]
        self._depth = self.ctx.depth_renderbuffer(size)
        self.fbo = self.ctx.framebuffer(self._targets, self._depth)
        self._buffers = []
        self.vao = None
        self.scene = None

    def set_scene(self, scene):
        for b in self._buffers:
            b.release()
        if self.vao is not None:
            self.vao.release()
        m = scene.mesh
        vertices = np.hstack([m.positions, m.normals, m.material]).astype(np.float32)
        vbo = self.ctx.buffer(vertices.tobytes())
        ibo = self.ctx.buffer(m.indices.astype(np.uint32).tobytes())
        self._buffers = [vbo, ibo]
        self.vao = self.ctx.vertex_array(
            self.program, [(vbo, "3f 3f 4f", "in_position", "in_normal", "in_material")],
            index_buffer=ibo, index_element_size=4)
        self.scene = scene

    def render(self, pose) -> GeometryFrame:
        if self.vao is None:
            raise RuntimeError("Renderer.set_scene() first")
        pose = np.asarray(pose, np.float64)
        world_to_camera = np.linalg.inv(pose)
        self.program["world_to_camera"].write(world_to_camera.T.astype(np.float32).tobytes())
        self.fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.vao.render()
        # fresh arrays each frame: the returned frame keeps views of them (no copies)
        pa, nc = (np.empty((self.intrinsics.height, self.intrinsics.width, 4), np.float32)
                  for _ in range(2))
        self.fbo.read_into(pa, attachment=0, components=4, dtype="f4")
        self.fbo.read_into(nc, attachment=1, components=4, dtype="f4")
        points, normal = pa[..., :3], nc[..., :3]
        x, y, z = pa[..., 0], pa[..., 1], pa[..., 2]
        radial = x * x
        radial += y * y
        radial += z * z
        np.sqrt(radial, out=radial)
        covered = nc[..., 3] > 0.5
        # cos(incidence) = -n . p / |p|, 0 where nothing was rendered
        cos_inc = nc[..., 0] * x
        cos_inc += nc[..., 1] * y
        cos_inc += nc[..., 2] * z
        cos_inc /= -np.maximum(radial, np.float32(1e-9))
        cos_inc[~covered] = 0
        np.clip(cos_inc, 0, 1, out=cos_inc)
        valid = covered & (radial >= VALID_RANGE_M[0]) & (radial < VALID_RANGE_M[1])
        radial[~covered] = 0
        return GeometryFrame(radial, points, np.ascontiguousarray(pa[..., 3]), normal, cos_inc,
                             valid, pose)

    def close(self):
        for obj in self._buffers + self._targets + [self._depth, self.fbo, self.program]:
            obj.release()
        if self.vao is not None:
            self.vao.release()
        if self._own_ctx:
            self.ctx.release()
