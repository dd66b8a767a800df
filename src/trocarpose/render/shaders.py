"""GLSL programs of the renderer: a shaded metal pass and an exact instance-id/depth pass.

Both vertex shaders work in the OpenCV camera frame (x right, y down, z forward, mm) and use the
projection of :func:`trocarpose.render.projection.gl_projection_from_K`.
"""

SHADE_VS = """
#version 330
uniform mat4 u_P;
uniform mat3 u_R;
uniform vec3 u_t;
uniform vec4 u_clip;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_pos;
out vec3 v_nrm;
void main() {
    v_pos = u_R * in_pos + u_t;
    v_nrm = u_R * in_normal;
    gl_ClipDistance[0] = dot(u_clip.xyz, v_pos) + u_clip.w;
    gl_Position = u_P * vec4(v_pos, 1.0);
}
"""

# The shading pass also writes the instance id and camera z (second colour attachment): with an
# odd supersampling factor the centre sample of each pixel's block sits exactly on the pixel
# centre, so one pass gives the anti-aliased colour and the exact single-sample masks.
# Cook-Torrance: GGX distribution, Smith-Schlick geometry, Schlick Fresnel (Karis, "Real Shading
# in Unreal Engine 4", SIGGRAPH 2013), metallic-roughness parametrisation (glTF 2.0), plus an
# analytic "studio" environment so that metal shows bright rims where it faces the lamp side.
SHADE_FS = """
#version 330
uniform vec3 u_base;
uniform float u_metallic;
uniform float u_roughness;
uniform float u_specular;
uniform int u_nlights;
uniform vec3 u_ldir[4];
uniform vec3 u_lrad[4];
uniform vec3 u_ambient;
uniform vec3 u_env;
uniform vec3 u_envdir;
uniform float u_id;
in vec3 v_pos;
in vec3 v_nrm;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_id;
const float INV_PI = 0.31830989;

float pow5(float x) { float x2 = x * x; return x2 * x2 * x; }

void main() {
    // (pow() is slow on the llvmpipe software rasteriser: powers are spelled out.)
    vec3 V = normalize(-v_pos);
    vec3 N = normalize(v_nrm);
    float NdV = dot(N, V);
    // Two-sided: open or inconsistently wound CAD meshes still shade from the viewer's side.
    if (NdV < 0.0) { N = -N; NdV = -NdV; }
    NdV = max(NdV, 1e-4);
    float r = clamp(u_roughness, 0.04, 1.0);
    float a2 = r * r * r * r;
    float k = (r + 1.0) * (r + 1.0) * 0.125;
    vec3 F0 = mix(vec3(0.04), u_base, u_metallic);
    vec3 kd = u_base * ((1.0 - u_metallic) * INV_PI);
    float Gv = NdV / (NdV * (1.0 - k) + k);
    vec3 col = u_ambient * (kd + F0);
    for (int i = 0; i < u_nlights; ++i) {
        vec3 L = u_ldir[i];
        float NdL = dot(N, L);
        if (NdL > 0.0) {
            vec3 H = normalize(L + V);
            float NdH = max(dot(N, H), 0.0);
            float d = NdH * NdH * (a2 - 1.0) + 1.0;
            // D * G / (4 NdV NdL) * NdL, with D = a2 / (pi d^2), G = Gv * Gl
            float dg = a2 * INV_PI / (d * d) * Gv / ((NdL * (1.0 - k) + k) * 4.0 * NdV);
            vec3 F = F0 + (1.0 - F0) * pow5(1.0 - max(dot(V, H), 0.0));
            col += (kd * (vec3(1.0) - F) * NdL + (u_specular * dg * NdL) * F) * u_lrad[i];
        }
    }
    // Environment reflection: a lobe around the reflected ray, widened by roughness, over a dim
    // floor; Fresnel with roughness (Lagarde's approximation) brightens grazing rims.
    vec3 Rv = reflect(-V, N);
    float e = max(dot(Rv, u_envdir), 0.0);
    float p = mix(60.0, 2.0, r);
    float lobe = 0.4 + 0.6 * exp2(p * log2(max(e, 1e-6))) * (p + 2.0) * (1.0 / 12.0);
    vec3 Fr = F0 + (max(vec3(1.0 - r), F0) - F0) * pow5(1.0 - NdV);
    col += (u_specular * lobe) * u_env * Fr;
    // Soft shoulder so highlights go to white instead of clipping per channel into a hue shift;
    // then display encoding with gamma 2 (sqrt: cheap, close to sRGB).
    col = col / (1.0 + 0.15 * col);
    col = clamp(col, 0.0, 1.0);
    f_color = vec4(sqrt(col), 1.0);
    f_id = vec2(u_id, v_pos.z);
}
"""

ID_VS = """
#version 330
invariant gl_Position;  // the id and mask programs must rasterise the very same pixels
uniform mat4 u_P;
uniform mat3 u_R;
uniform vec3 u_t;
uniform vec4 u_clip;
in vec3 in_pos;
out float v_z;
void main() {
    vec3 p = u_R * in_pos + u_t;
    v_z = p.z;
    gl_ClipDistance[0] = dot(u_clip.xyz, p) + u_clip.w;
    gl_Position = u_P * vec4(p, 1.0);
}
"""

# Instance id (exact for ids < 2^24 in a float channel) and camera z [mm], perspective-correctly
# interpolated: the z of the surface point seen through the pixel centre.
ID_FS = """
#version 330
uniform float u_id;
in float v_z;
out vec2 f_out;
void main() {
    f_out = vec2(u_id, v_z);
}
"""

# Silhouettes of up to 4 overlapping objects at once: object k writes 1 into channel k, combined
# with MAX blending and no depth test, so each channel is one object's unoccluded mask.
MASK_FS = """
#version 330
uniform vec4 u_onehot;
in float v_z;
out vec4 f_mask;
void main() {
    f_mask = u_onehot;
}
"""
