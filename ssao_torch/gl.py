"""A headless OpenGL 3.3 context (moderngl, EGL) that runs fragment shaders over G-buffer textures.

This is what checks an exported shader on a *real* driver: Mesa llvmpipe on a CPU machine, the
vendor's driver on a GPU one. Nothing here is mocked.

Row order: torch images have row 0 at the **top**, GL textures and framebuffers have row 0 at the
**bottom**. :func:`_gl_rows` is the one place where rows are flipped; it is used for every upload
and every read-back (the flip is its own inverse).

Textures follow LearnOpenGL's G-buffer: 32-bit float (``RGB32F`` for positions and normals,
``R32F`` for depth and AO), ``GL_NEAREST`` filtering and ``CLAMP_TO_EDGE``. The screen quad is
LearnOpenGL's: two triangles over NDC ``[−1, 1]²`` with ``TexCoords`` from ``(0, 0)`` to
``(1, 1)``, so a fragment's ``TexCoords`` is its pixel centre.
"""
from __future__ import annotations

import numpy as np

__all__ = ["GLUnavailableError", "GLRunner", "create_context", "INSTALL_HINT", "VERTEX_SHADER"]

#: what to install when no context can be created (Debian/Ubuntu package names)
INSTALL_HINT = ("install moderngl (pip install 'ssao_torch[gl]') and the system OpenGL/EGL libraries "
                "(Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri libgles2)")

#: LearnOpenGL's screen-quad vertex shader (``ssao.vs``)
VERTEX_SHADER = """#version 330 core
layout (location = 0) in vec2 aPos;
layout (location = 1) in vec2 aTexCoords;

out vec2 TexCoords;

void main()
{
    TexCoords = aTexCoords;
    gl_Position = vec4(aPos, 0.0, 1.0);
}
"""

_QUAD = np.array([  # x, y, u, v: a triangle strip over the whole viewport
    -1.0, -1.0, 0.0, 0.0,
    1.0, -1.0, 1.0, 0.0,
    -1.0, 1.0, 0.0, 1.0,
    1.0, 1.0, 1.0, 1.0,
], dtype="f4")


class GLUnavailableError(RuntimeError):
    """No OpenGL 3.3 context could be created (moderngl missing, no EGL/GL driver)."""


def create_context(require: int = 330):
    """A standalone (headless) moderngl context through EGL, OpenGL ``require`` (3.3) or newer.

    Raises :class:`GLUnavailableError` with one line naming what to install.
    """
    try:
        import moderngl
    except ImportError as e:
        raise GLUnavailableError(f"no OpenGL context: moderngl is not installed ({e}); {INSTALL_HINT}") from None
    try:
        return moderngl.create_standalone_context(backend="egl", require=require)
    except Exception as e:  # moderngl raises plain Exception subclasses from glcontext
        msg = " ".join(str(e).split()) or type(e).__name__
        raise GLUnavailableError(f"no OpenGL {require // 100}.{require % 100 // 10} context through EGL ({msg}); "
                                 f"{INSTALL_HINT}") from None


def _gl_rows(img: np.ndarray) -> np.ndarray:
    """The one row flip between torch (row 0 = top) and GL (row 0 = bottom); its own inverse."""
    return np.ascontiguousarray(img[::-1])


class GLRunner:
    """Runs full-screen fragment shaders on an offscreen ``R32F`` framebuffer.

    Args:
        ctx: a moderngl context (default: :func:`create_context`).

    Textures are given as ``{uniform name: array}`` with arrays ``(H, W)`` or ``(H, W, C)``
    (``C`` in 1..4), **row 0 = top** (torch's order), float32; they are uploaded as ``R32F`` /
    ``RGB32F`` ... with ``GL_NEAREST`` and ``CLAMP_TO_EDGE``. The result is ``(H, W)`` float32, row 0
    = top.
    """

    def __init__(self, ctx=None):
        self.ctx = create_context() if ctx is None else ctx
        self._programs: dict[str, object] = {}
        self._vbo = self.ctx.buffer(_QUAD.tobytes())

    @property
    def renderer(self) -> str:
        """``GL_RENDERER`` / ``GL_VERSION`` of the driver, e.g. ``llvmpipe (LLVM 15.0.6, 256 bits) / 4.5 (Core Profile) Mesa 22.3.6``."""
        info = self.ctx.info
        return f"{info.get('GL_RENDERER', '?')} / {info.get('GL_VERSION', '?')}"

    def program(self, fragment_source: str):
        """The compiled (cached) program of LearnOpenGL's quad vertex shader and ``fragment_source``.

        A compile or link error is raised as ``ValueError`` with the driver's log.
        """
        prog = self._programs.get(fragment_source)
        if prog is None:
            try:
                prog = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=fragment_source)
            except Exception as e:
                raise ValueError(f"fragment shader: the driver refused it: {e}") from None
            self._programs[fragment_source] = prog
        return prog

    def texture(self, img: np.ndarray):
        """Upload a top-row-0 float image ``(H, W)`` or ``(H, W, C)`` as a 32-bit float texture."""
        a = np.asarray(img, dtype=np.float32)
        if a.ndim == 2:
            a = a[:, :, None]
        if a.ndim != 3 or not 1 <= a.shape[2] <= 4:
            raise ValueError(f"img: expected shape (H, W) or (H, W, C) with C in 1..4, got {a.shape}")
        H, W, C = a.shape
        tex = self.ctx.texture((W, H), C, _gl_rows(a).tobytes(), dtype="f4")
        import moderngl

        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        tex.repeat_x = tex.repeat_y = False  # CLAMP_TO_EDGE
        return tex

    def run(self, fragment_source: str, textures: dict, uniforms: dict | None = None, *,
            size: tuple[int, int] | None = None) -> np.ndarray:
        """Draw the screen quad with ``fragment_source`` into an ``H×W`` ``R32F`` target; return it.

        Args:
            fragment_source: GLSL fragment shader writing ``out float FragColor``.
            textures: ``{sampler name: (H, W[, C]) array or moderngl texture}``; samplers the
                program optimised away are ignored.
            uniforms: ``{name: value}``; a ``(4, 4)`` array is a ``mat4`` given row-major with column
                vectors (torch's convention) and is uploaded column-major, as GL expects.
            size: ``(H, W)`` of the target (default: the first texture's size).

        Returns:
            ``(H, W)`` float32, row 0 = top.
        """
        prog = self.program(fragment_source)
        texs, owned = [], []
        for name, img in textures.items():
            if isinstance(img, np.ndarray):
                tex = self.texture(img)
                owned.append(tex)
            else:
                tex = img
            texs.append((name, tex))
        if size is None:
            if not texs:
                raise ValueError("size: expected (H, W) when no texture is given")
            W, H = texs[0][1].size
        else:
            H, W = size
        out = self.ctx.texture((W, H), 1, dtype="f4")
        fbo = self.ctx.framebuffer(color_attachments=[out])
        # a shader that never reads TexCoords has no aTexCoords attribute: skip its 8 bytes
        content = (self._vbo, "2f 2f", "aPos", "aTexCoords") if "aTexCoords" in prog else (self._vbo, "2f 8x", "aPos")
        vao = self.ctx.vertex_array(prog, [content])
        try:
            for unit, (name, tex) in enumerate(texs):
                if name in prog:
                    tex.use(location=unit)
                    prog[name].value = unit
            for name, v in (uniforms or {}).items():
                if name not in prog:
                    continue
                a = np.asarray(v, dtype=np.float32)
                if a.shape == (4, 4):
                    prog[name].write(np.ascontiguousarray(a.T).tobytes())  # column-major
                else:
                    prog[name].value = a.item() if a.ndim == 0 else tuple(a.reshape(-1).tolist())
            fbo.use()
            self.ctx.viewport = (0, 0, W, H)
            self.ctx.disable(self.ctx.BLEND | self.ctx.DEPTH_TEST)
            fbo.clear(0.0, 0.0, 0.0, 0.0)
            vao.render(mode=self.ctx.TRIANGLE_STRIP)
            data = np.frombuffer(fbo.read(components=1, dtype="f4", alignment=1), dtype=np.float32)
            return _gl_rows(data.reshape(H, W))
        finally:
            vao.release()
            fbo.release()
            out.release()
            for t in owned:
                t.release()

    def release(self) -> None:
        """Free the programs, the quad and the context."""
        for p in self._programs.values():
            p.release()
        self._programs.clear()
        self._vbo.release()
        self.ctx.release()
