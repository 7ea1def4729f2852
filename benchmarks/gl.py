"""The OpenGL peer: fixed-function lighting on a headless EGL context (Mesa llvmpipe on a CPU).

Renders a `Scene` the way `render(..., shading="gouraud", specular="blinn")` does, with
OpenGL 1.x lighting: `glShadeModel(GL_SMOOTH)`, one `GL_LIGHTi` per point light (diffuse =
specular = Ii, ambient 0, `GL_CONSTANT/LINEAR/QUADRATIC_ATTENUATION` = the light's
`attenuation` (kc, kl, kq)), `GL_LIGHT_MODEL_AMBIENT = Ia`,
`GL_LIGHT_MODEL_LOCAL_VIEWER`, one-sided lighting, and the material (GL_AMBIENT = ra,
GL_DIFFUSE = rd, GL_SPECULAR = rs, GL_SHININESS = h <= 128). `"flat"` is `GL_FLAT` (the
provoking vertex's colour: OpenGL's flat model, not ours) and `"phong"` a small GLSL
per-fragment shader of our Phong model (`R.E`), so each of our modes has a peer to time.

Colour goes into an RGBA32F framebuffer object with clamping off and is read back with
`glReadPixels` as floats; rows are flipped to our convention (row 0 at the top).

Needs PyOpenGL and Mesa's EGL (Debian: libegl1, libegl-mesa0, libgl1-mesa-dri). The
environment variables `PYOPENGL_PLATFORM=egl` and `EGL_PLATFORM=surfaceless` must be set
before OpenGL is first imported; `GLRenderer()` sets them if unset and raises
`GLUnavailable` where no context can be made.
"""

import ctypes
import os

import numpy as np

MAX_SHININESS = 128.0

_VERTEX = """
#version 120
varying vec3 position;
varying vec3 normal;
void main() {
    position = gl_Vertex.xyz;
    normal = gl_Normal;
    gl_Position = gl_ModelViewProjectionMatrix * gl_Vertex;
}
"""

_FRAGMENT = """
#version 120
uniform vec3 eye;
uniform vec3 ambient;
uniform vec3 light_position[8];
uniform vec3 light_intensity[8];
uniform vec3 light_attenuation[8];
uniform int num_lights;
uniform vec3 ra;
uniform vec3 rd;
uniform vec3 rs;
uniform float h;
varying vec3 position;
varying vec3 normal;
void main() {
    vec3 n = normalize(normal);
    vec3 e = normalize(eye - position);
    vec3 colour = ambient * ra;
    for (int i = 0; i < num_lights; ++i) {
        vec3 offset = light_position[i] - position;
        float d = length(offset);
        vec3 k = light_attenuation[i];
        vec3 l = offset / d;
        float nl = dot(n, l);
        if (nl > 0.0) {
            float re = max(dot(2.0 * nl * n - l, e), 0.0);
            float falloff = 1.0 / (k.x + k.y * d + k.z * d * d);
            colour += falloff * light_intensity[i] * (rd * nl + rs * (re > 0.0 ? pow(re, h) : 0.0));
        }
    }
    gl_FragColor = vec4(colour, 1.0);
}
"""


class GLUnavailable(RuntimeError):
    """No OpenGL context could be made here (PyOpenGL or Mesa's EGL missing or failing)."""


def look_at(eye, target, up) -> np.ndarray:
    """The gluLookAt view matrix (4, 4), row-major."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    """The gluPerspective projection matrix (4, 4), row-major."""
    f = 1.0 / np.tan(np.deg2rad(fov_y) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2], m[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


class GLRenderer:
    """One headless OpenGL context with a float framebuffer; `upload` a scene, then `draw`."""

    def __init__(self):
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        os.environ.setdefault("EGL_PLATFORM", "surfaceless")
        try:
            from OpenGL import EGL, GL
        except Exception as e:  # ImportError, or a missing libEGL raising on load
            raise GLUnavailable(f"PyOpenGL with EGL is not importable: {e}") from e
        self.GL, self.EGL = GL, EGL
        try:
            self._make_context()
        except GLUnavailable:
            raise
        except Exception as e:
            raise GLUnavailable(f"no EGL context: {e}") from e
        self.size = None
        self.buffers = []
        self.program = None
        self.num_indices = 0

    def _make_context(self):
        EGL = self.EGL
        display = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        major, minor = EGL.EGLint(), EGL.EGLint()
        if not display or not EGL.eglInitialize(display, ctypes.pointer(major), ctypes.pointer(minor)):
            raise GLUnavailable("eglInitialize failed (no Mesa EGL? try EGL_PLATFORM=surfaceless)")
        attrs = [EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT, EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT, EGL.EGL_NONE]
        config, count = EGL.EGLConfig(), EGL.EGLint()
        if not EGL.eglChooseConfig(display, (EGL.EGLint * len(attrs))(*attrs), ctypes.pointer(config), 1, ctypes.pointer(count)) or count.value < 1:
            raise GLUnavailable("no EGL config with OpenGL and pbuffers")
        if not EGL.eglBindAPI(EGL.EGL_OPENGL_API):
            raise GLUnavailable("eglBindAPI(EGL_OPENGL_API) failed")
        pbuffer = (EGL.EGLint * 5)(EGL.EGL_WIDTH, 1, EGL.EGL_HEIGHT, 1, EGL.EGL_NONE)
        surface = EGL.eglCreatePbufferSurface(display, config, pbuffer)
        context = EGL.eglCreateContext(display, config, EGL.EGL_NO_CONTEXT, None)
        if not context or not EGL.eglMakeCurrent(display, surface, surface, context):
            raise GLUnavailable("eglCreateContext/eglMakeCurrent failed")
        self.display, self.surface, self.context = display, surface, context

    @property
    def renderer(self) -> str:
        return self.GL.glGetString(self.GL.GL_RENDERER).decode()

    @property
    def version(self) -> str:
        return self.GL.glGetString(self.GL.GL_VERSION).decode()

    def _framebuffer(self, width: int, height: int):
        GL = self.GL
        if self.size == (width, height):
            return
        if self.size is not None:
            GL.glDeleteFramebuffers(1, [self.fbo])
            GL.glDeleteRenderbuffers(2, [self.colour, self.depth])
        self.fbo = GL.glGenFramebuffers(1)
        self.colour, self.depth = GL.glGenRenderbuffers(2)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self.colour)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_RGBA32F, width, height)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self.depth)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, GL.GL_DEPTH_COMPONENT32F, width, height)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, self.fbo)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_COLOR_ATTACHMENT0, GL.GL_RENDERBUFFER, self.colour)
        GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, GL.GL_DEPTH_ATTACHMENT, GL.GL_RENDERBUFFER, self.depth)
        if GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER) != GL.GL_FRAMEBUFFER_COMPLETE:
            raise GLUnavailable("the RGBA32F framebuffer is incomplete")
        GL.glViewport(0, 0, width, height)
        self.size = (width, height)

    def upload(self, scene, uv=None) -> None:
        """Put the scene's mesh (positions, vertex normals, faces) into buffer objects; with `uv` `(F, 3, 2)`
        (a texture's coordinates per face corner), every corner is its own vertex carrying its coordinates."""
        GL = self.GL
        if self.buffers:
            GL.glDeleteBuffers(len(self.buffers), self.buffers)
        mesh = scene.mesh
        vertices, normals, faces = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces)
        arrays = []
        if uv is not None:  # unrolled: a vertex on a seam has other coordinates in each face
            vertices, normals = vertices[faces].reshape(-1, 3), normals[faces].reshape(-1, 3)
            faces = np.arange(faces.size).reshape(-1, 3)
            arrays = [np.ascontiguousarray(np.asarray(uv).reshape(-1, 2), np.float32)]
        vertices = np.ascontiguousarray(vertices, np.float32)
        normals = np.ascontiguousarray(normals, np.float32)
        faces = np.ascontiguousarray(faces, np.uint32)
        self.buffers = list(GL.glGenBuffers(3 + len(arrays)))
        targets = (GL.GL_ARRAY_BUFFER, GL.GL_ARRAY_BUFFER, GL.GL_ELEMENT_ARRAY_BUFFER) + (GL.GL_ARRAY_BUFFER,) * len(arrays)
        for target, buf, data in zip(targets, self.buffers, (vertices, normals, faces, *arrays)):
            GL.glBindBuffer(target, buf)
            GL.glBufferData(target, data.nbytes, data, GL.GL_STATIC_DRAW)
        GL.glEnableClientState(GL.GL_VERTEX_ARRAY)
        GL.glEnableClientState(GL.GL_NORMAL_ARRAY)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self.buffers[0])
        GL.glVertexPointer(3, GL.GL_FLOAT, 0, None)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self.buffers[1])
        GL.glNormalPointer(GL.GL_FLOAT, 0, None)
        if arrays:
            GL.glEnableClientState(GL.GL_TEXTURE_COORD_ARRAY)
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self.buffers[3])
            GL.glTexCoordPointer(2, GL.GL_FLOAT, 0, None)
        else:
            GL.glDisableClientState(GL.GL_TEXTURE_COORD_ARRAY)
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, self.buffers[2])
        self.num_indices = faces.size

    def _texture(self, albedo) -> None:
        """A `diffphong.Albedo` texture as OpenGL's: RGB32F, `GL_LINEAR` both ways, no mipmaps, `GL_REPEAT` or
        `GL_CLAMP_TO_EDGE`, `GL_MODULATE`d with the lit colour (the specular added after it, below)."""
        GL = self.GL
        if albedo is None:
            GL.glDisable(GL.GL_TEXTURE_2D)
            return
        if albedo.kind != "texture":
            raise ValueError(f"the OpenGL peer draws texture albedo only, not {albedo.kind}")
        if getattr(self, "texture_id", None) is None:
            self.texture_id = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_2D, self.texture_id)
        image = np.ascontiguousarray(np.asarray(albedo.image())[::-1], np.float32)  # GL's row 0 is the bottom (v = 0)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        GL.glTexImage2D(GL.GL_TEXTURE_2D, 0, GL.GL_RGB32F, image.shape[1], image.shape[0], 0, GL.GL_RGB, GL.GL_FLOAT, image)
        wrap = GL.GL_REPEAT if albedo.wrap == "repeat" else GL.GL_CLAMP_TO_EDGE
        for name, value in ((GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR), (GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR),
                            (GL.GL_TEXTURE_WRAP_S, wrap), (GL.GL_TEXTURE_WRAP_T, wrap), (GL.GL_TEXTURE_MAX_LEVEL, 0)):
            GL.glTexParameteri(GL.GL_TEXTURE_2D, name, value)
        GL.glTexEnvi(GL.GL_TEXTURE_ENV, GL.GL_TEXTURE_ENV_MODE, GL.GL_MODULATE)
        GL.glEnable(GL.GL_TEXTURE_2D)

    def _phong_program(self):
        if self.program is None:
            from OpenGL.GL import shaders

            self.program = shaders.compileProgram(
                shaders.compileShader(_VERTEX, self.GL.GL_VERTEX_SHADER),
                shaders.compileShader(_FRAGMENT, self.GL.GL_FRAGMENT_SHADER),
            )
        return self.program

    def setup(self, scene, material, shading: str = "gouraud") -> None:
        """Set camera, lights and material state for `draw` (fixed-function, or GLSL for phong)."""
        GL = self.GL
        camera, lights = scene.camera, scene.lights
        if camera.projection != "perspective":
            raise ValueError("the OpenGL peer supports perspective cameras only")
        self._framebuffer(camera.width, camera.height)
        for cap in (GL.GL_CLAMP_READ_COLOR, GL.GL_CLAMP_VERTEX_COLOR, GL.GL_CLAMP_FRAGMENT_COLOR):
            GL.glClampColor(cap, GL.GL_FALSE)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_CULL_FACE)
        GL.glDisable(GL.GL_DITHER)
        GL.glClearColor(0, 0, 0, 0)
        eye = np.asarray(camera.eye, np.float64)
        # Near and far bracket the mesh: depth precision only decides ties at silhouettes.
        v = np.asarray(scene.mesh.vertices, np.float64)
        dist = np.linalg.norm(v - eye, axis=1)
        near, far = max(float(np.asarray(camera.near)), 0.5 * dist.min()), 2.0 * dist.max()
        proj = perspective(float(np.asarray(camera.fov_y)), camera.width / camera.height, near, far)
        view = look_at(eye, np.asarray(camera.target), np.asarray(camera.up))
        GL.glMatrixMode(GL.GL_PROJECTION)
        GL.glLoadMatrixd(proj.T)
        GL.glMatrixMode(GL.GL_MODELVIEW)
        GL.glLoadMatrixd(view.T)
        ambient = np.asarray(scene.ambient, np.float64)
        position = np.asarray(lights.position, np.float64)
        intensity = np.asarray(lights.intensity, np.float64)
        attenuation = np.asarray(lights.attenuation, np.float64)
        albedo = material.rd if hasattr(material.rd, "kind") else None  # a diffphong.Albedo
        if albedo is not None and (shading != "gouraud" or albedo.ambient is False and np.any(ambient != 0)):
            raise ValueError("the OpenGL peer textures Gouraud shading only, and GL_MODULATE multiplies the ambient"
                             " light too: the albedo needs ambient=True, or the scene no ambient light")
        rd_gl = np.ones(3) if albedo is not None else material.rd  # GL_MODULATE: the texture is rd
        ra, rd, rs = (np.broadcast_to(np.asarray(x, np.float64), (3,)) for x in (material.ra, rd_gl, material.rs))
        h = float(np.asarray(material.h))
        self._texture(albedo)
        if shading == "phong":
            program = self._phong_program()
            GL.glUseProgram(program)
            loc = lambda name: GL.glGetUniformLocation(program, name)  # noqa: E731
            GL.glUniform3f(loc("eye"), *eye)
            GL.glUniform3f(loc("ambient"), *ambient)
            GL.glUniform3fv(loc("light_position"), len(position), position.astype(np.float32))
            GL.glUniform3fv(loc("light_intensity"), len(position), intensity.astype(np.float32))
            GL.glUniform3fv(loc("light_attenuation"), len(position), attenuation.astype(np.float32))
            GL.glUniform1i(loc("num_lights"), len(position))
            for name, value in (("ra", ra), ("rd", rd), ("rs", rs)):
                GL.glUniform3f(loc(name), *value)
            GL.glUniform1f(loc("h"), h)
            GL.glDisable(GL.GL_LIGHTING)
            return
        GL.glUseProgram(0)
        if h > MAX_SHININESS:
            raise ValueError(f"GL_SHININESS must be <= {MAX_SHININESS}, got h = {h}")
        GL.glShadeModel(GL.GL_FLAT if shading == "flat" else GL.GL_SMOOTH)
        GL.glEnable(GL.GL_LIGHTING)
        GL.glLightModelfv(GL.GL_LIGHT_MODEL_AMBIENT, [*ambient, 1.0])
        GL.glLightModeli(GL.GL_LIGHT_MODEL_LOCAL_VIEWER, GL.GL_TRUE)
        GL.glLightModeli(GL.GL_LIGHT_MODEL_TWO_SIDE, GL.GL_FALSE)
        # With a texture the specular is added after GL_MODULATE (our Gouraud model's separate specular colour).
        GL.glLightModeli(GL.GL_LIGHT_MODEL_COLOR_CONTROL,
                         GL.GL_SINGLE_COLOR if albedo is None else GL.GL_SEPARATE_SPECULAR_COLOR)
        for i in range(8):
            GL.glDisable(GL.GL_LIGHT0 + i)
        for i, (p, c, k) in enumerate(zip(position, intensity, attenuation)):
            light = GL.GL_LIGHT0 + i
            GL.glEnable(light)
            GL.glLightfv(light, GL.GL_POSITION, [*p, 1.0])  # transformed by the view matrix loaded above
            GL.glLightfv(light, GL.GL_AMBIENT, [0.0, 0.0, 0.0, 1.0])
            GL.glLightfv(light, GL.GL_DIFFUSE, [*c, 1.0])
            GL.glLightfv(light, GL.GL_SPECULAR, [*c, 1.0])
            GL.glLightf(light, GL.GL_CONSTANT_ATTENUATION, float(k[0]))
            GL.glLightf(light, GL.GL_LINEAR_ATTENUATION, float(k[1]))
            GL.glLightf(light, GL.GL_QUADRATIC_ATTENUATION, float(k[2]))
            GL.glLightf(light, GL.GL_SPOT_CUTOFF, 180.0)
        GL.glDisable(GL.GL_COLOR_MATERIAL)
        face = GL.GL_FRONT_AND_BACK
        GL.glMaterialfv(face, GL.GL_AMBIENT, [*ra, 1.0])
        GL.glMaterialfv(face, GL.GL_DIFFUSE, [*rd, 1.0])
        GL.glMaterialfv(face, GL.GL_SPECULAR, [*rs, 1.0])
        GL.glMaterialfv(face, GL.GL_EMISSION, [0.0, 0.0, 0.0, 1.0])
        GL.glMaterialf(face, GL.GL_SHININESS, h)

    def draw(self) -> np.ndarray:
        """Clear, draw the uploaded mesh with the state of `setup`, read back: `(H, W, 3)` float32."""
        GL = self.GL
        width, height = self.size
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glDrawElements(GL.GL_TRIANGLES, self.num_indices, GL.GL_UNSIGNED_INT, None)
        pixels = GL.glReadPixels(0, 0, width, height, GL.GL_RGB, GL.GL_FLOAT)
        image = np.frombuffer(pixels, np.float32).reshape(height, width, 3)
        return image[::-1]

    def render(self, scene, material, shading: str = "gouraud") -> np.ndarray:
        """`upload`, `setup` and `draw` in one call."""
        self.upload(scene, getattr(material.rd, "uv", None))
        self.setup(scene, material, shading)
        return self.draw()


def mesa_version() -> str | None:
    """The Mesa version string of a fresh GL context, or None where OpenGL is unavailable."""
    try:
        return GLRenderer().version
    except GLUnavailable:
        return None
