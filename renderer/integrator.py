"""The renderer's integrator: a Mitsuba 3 path tracer that writes every format §1 layer.

Imported by render.mitsuba() after the variant is set (Mitsuba's Python types depend on it).
"""

import os

import drjit as dr
import mitsuba as mi

INTEGRATOR_NAME = "kpcn_split_path"
# Per-sample channels after the beauty RGB, in this order (the integrator's aov_names()).
SAMPLE_LAYERS = (("diffuse", 3), ("albedo", 3), ("normal", 3), ("depth", 1))
# With `moments`: per layer, the per-sample sum over channels of x^2.
MOMENT_LAYERS = ("default", "diffuse", "specular", "albedo", "normal", "depth")

def mis_weight(pdf_a, pdf_b):
    """Power heuristic (exponent 2): pdf_a^2 / (pdf_a^2 + pdf_b^2), 0 where pdf_a is 0.

    Written as 1 / (1 + (pdf_b / pdf_a)^2): the squares of float32 densities overflow (a light
    seen at a grazing angle: pdf ~1e20) or underflow (~1e-20) and would give inf/inf or 0/0, a
    NaN weight that poisons the whole pixel; the ratio stays exact there. Anything still not
    finite (both densities infinite) weighs 0.
    """
    w = dr.select(pdf_a > 0, dr.rcp(1 + dr.square(pdf_b / pdf_a)), 0)
    return dr.detach(dr.select(dr.isfinite(w), w, 0))


def ignores_lobe_mask(value_diffuse, value_rest, value_all):
    """Whether a BSDF evaluation ignored BSDFContext.type_mask: its diffuse-only value and its
    diffuse-free value (Spectrum, per lane) add up to more than the whole value (1% slack for
    rounding). A BSDF that honours the mask splits its value between the two; `principled`
    returns the whole value for both (its eval never reads the context). False where the BSDF
    is 0 in that direction (nothing to split)."""
    parts, whole = dr.sum(value_diffuse + value_rest), dr.sum(value_all)
    return (whole > 0) & (parts > 1.01 * whole)


PRINCIPLED_SPLIT_NAME = "kpcn_principled"
ALL_BUT_DIFFUSE = int(mi.BSDFFlags.All) & ~int(mi.BSDFFlags.Diffuse)   # a lobe mask: every lobe but the diffuse ones


def schlick_weight(cos_theta):
    """(1 - cos)^5 with cos clipped to [0, 1]: Schlick's Fresnel weight, as the Disney BRDF uses it."""
    m = dr.clip(1 - cos_theta, 0, 1)
    return dr.square(dr.square(m)) * m


class SplitPrincipledBSDF(mi.BSDF):
    """Mitsuba's `principled` BSDF with a diffuse lobe that can be evaluated apart.

    Mitsuba's principled eval ignores BSDFContext.type_mask, so the split integrator could not tell
    its diffuse lobe from its highlights (renderer 1 counted all of it as diffuse, renderer 2 all of
    it as specular). This wrapper samples and evaluates exactly as the principled BSDF inside it
    (the same parameters), and evaluates with a lobe mask as a BSDF should:
    - Diffuse only: the Disney diffuse lobe (Burley 2012, "Physically Based Shading at Disney",
      section 5.3: Lambert with a Schlick-weighted retro-reflection, blended towards the
      Hanrahan-Krueger fake subsurface by `flatness`), weighted by (1 - metallic)(1 - spec_trans)
      as principled weighs it: f_d = w base_color / pi (f_diff + f_retro) |cos theta_o|
      (cosine-weighted, as Mitsuba's eval returns it);
    - every lobe but the diffuse ones: the whole value minus f_d (specular reflection and
      transmission, clearcoat and sheen);
    - both: the whole value.
    The diffuse reflectance (the albedo feature) is w base_color, the lobe's weight: 0 for a metal.
    The scene loaders put it in place of every `principled`: load_xml_scene for XML scenes,
    with_split_principled for mi.load_dict ones.
    """

    def __init__(self, props):
        super().__init__(props)
        inner = mi.Properties(props)
        inner.set_plugin_name("principled")
        self.inner = mi.PluginManager.instance().create_object(inner)
        # principled's defaults; a constant texture where the scene gives none
        self.textures = {name: props.get_texture(name, default) for name, default in
                         (("base_color", 0.5), ("roughness", 0.5), ("metallic", 0.0), ("spec_trans", 0.0),
                          ("flatness", 0.0))}
        self.has_flatness = "flatness" in props   # as principled: the subsurface blend only when given
        for name in props.keys():   # the inner BSDF read every parameter; this one only some
            props.mark_queried(name)
        self.m_flags = self.inner.flags()
        self.m_components = [self.inner.flags(i) for i in range(self.inner.component_count())]

    def _value(self, name, si, active):
        return self.textures[name].eval_1(si, active)

    def diffuse_weight(self, si, active):
        """(1 - metallic)(1 - spec_trans): principled's weight of its diffuse lobe, per lane."""
        return (1 - self._value("metallic", si, active)) * (1 - self._value("spec_trans", si, active))

    def base_color(self, si, active):
        return mi.Color3f(self.textures["base_color"].eval(si, active))

    def diffuse_lobe(self, si, wo, active):
        """f_d(wi, wo) |cos theta_o| of the diffuse lobe alone (Color3f), 0 below either side."""
        cos_i, cos_o = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
        weight = self.diffuse_weight(si, active)
        active = active & (cos_i > 0) & (cos_o > 0) & (weight > 0)
        fi, fo = schlick_weight(cos_i), schlick_weight(cos_o)
        f_diff = (1 - 0.5 * fi) * (1 - 0.5 * fo)
        cos_d = dr.dot(dr.normalize(si.wi + wo), wo)
        rr = 2 * self._value("roughness", si, active) * dr.square(cos_d)
        lobe = f_diff + rr * (fo + fi + fo * fi * (rr - 1))
        if self.has_flatness:
            fss = dr.lerp(1, rr / 2, fo) * dr.lerp(1, rr / 2, fi)
            subsurface = 1.25 * (fss * (dr.rcp(cos_o + cos_i) - 0.5) + 0.5)
            lobe = dr.lerp(lobe, subsurface, self._value("flatness", si, active))
        value = weight * cos_o * dr.inv_pi * lobe * self.base_color(si, active)
        return dr.select(active, value, 0)

    def eval(self, ctx, si, wo, active=True):
        whole_ctx = mi.BSDFContext(ctx.mode)
        diffuse_wanted = (ctx.type_mask & int(mi.BSDFFlags.Diffuse)) != 0
        rest_wanted = (ctx.type_mask & ALL_BUT_DIFFUSE) != 0
        if diffuse_wanted and rest_wanted:
            return self.inner.eval(whole_ctx, si, wo, active)
        if diffuse_wanted:
            return self.diffuse_lobe(si, wo, active)
        if rest_wanted:
            return dr.maximum(self.inner.eval(whole_ctx, si, wo, active) - self.diffuse_lobe(si, wo, active), 0)
        return mi.Color3f(0)

    def sample(self, ctx, si, sample1, sample2, active=True):
        return self.inner.sample(ctx, si, sample1, sample2, active)

    def pdf(self, ctx, si, wo, active=True):
        return self.inner.pdf(ctx, si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.inner.pdf(ctx, si, wo, active)

    def eval_diffuse_reflectance(self, si, active=True):
        return self.diffuse_weight(si, active) * self.base_color(si, active)

    def traverse(self, callback):
        self.inner.traverse(callback)

    def to_string(self):
        return f"SplitPrincipledBSDF[{self.inner}]"


class SplitPathIntegrator(mi.SamplingIntegrator):
    """Path tracer (NEE + MIS) writing every format §1 layer per sample.

    Channels per sample: the beauty `L` (RGB), then `diffuse` RGB, `albedo` RGB, `normal` XYZ,
    `depth`, and with `moments` the per-layer sums of squares (MOMENT_LAYERS order).

    The split happens at the first visible non-delta surface ("split vertex": the first hit
    whose BSDF has a diffuse or glossy lobe, after following mirror and glass bounces):
    - emission seen before it (emitters, the environment, through mirrors/glass) is specular;
    - next-event estimation at it adds the diffuse-lobe value f_d to `diffuse`;
    - its BSDF sample with weight f/p continues the path; the path's later contributions go
      to `diffuse` in the proportion f_d/f per channel (0 for a delta sample), which keeps both
      components unbiased: E[f/p * f_d/f * L] = integral of f_d L.
    Mitsuba's `principled` ignores the lobe mask: the scene loaders put SplitPrincipledBSDF in its
    place, which honours it. Any other BSDF that ignores the mask (ignores_lobe_mask) counts as
    having no diffuse lobe: all of its response is specular.
    `specular` = L - diffuse. Albedo is the split vertex's diffuse reflectance (0 for BSDFs
    without a diffuse lobe, e.g. rough conductors; for a BSDF that ignores the mask Mitsuba's value
    of it, a feature then, dividing nothing; not scaled by the mirror/glass throughput).
    Normal (world-space shading normal) and depth (distance along the camera ray) are those of
    the first hit, 0 where the camera ray leaves the scene.
    """

    def __init__(self, props):
        super().__init__(props)
        self.max_depth = props.get("max_depth", -1)
        self.rr_depth = props.get("rr_depth", 5)
        self.moments = props.get("moments", False)
        self.hide_emitters = props.get("hide_emitters", False)   # as `path`: none seen by a camera ray
        self.max_depth = 0xFFFFFFFF if self.max_depth < 0 else self.max_depth

    def aov_names(self):
        names = []
        for layer, channels in SAMPLE_LAYERS:
            names += [f"{layer}.{c}" for c in ("RGB" if channels == 3 else "Y")[:channels]]
        if self.moments:
            names += [f"m2.{layer}" for layer in MOMENT_LAYERS]
        return names

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        ctx = mi.BSDFContext()
        ctx_diffuse = mi.BSDFContext()
        ctx_diffuse.type_mask = mi.BSDFFlags.Diffuse
        ctx_rest = mi.BSDFContext()      # every lobe but the diffuse ones
        ctx_rest.type_mask = ALL_BUT_DIFFUSE

        ray = mi.Ray3f(ray)
        depth = mi.UInt32(0)
        L = mi.Spectrum(0)
        L_diffuse = mi.Spectrum(0)
        beta = mi.Spectrum(1)
        eta = mi.Float(1)
        active = mi.Bool(active)
        split_done = mi.Bool(False)      # the split vertex is behind us
        diffuse_share = mi.Spectrum(0)   # f_d / f of the split vertex's BSDF sample
        albedo = mi.Spectrum(0)
        normal = mi.Vector3f(0)
        distance = mi.Float(0)
        prev_si = dr.zeros(mi.Interaction3f)
        prev_pdf = mi.Float(1)
        prev_delta = mi.Bool(True)

        while dr.hint(active, label="SplitPathIntegrator"):
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=(depth == 0))
            first_hit = (depth == 0) & si.is_valid()
            normal[first_hit] = si.sh_frame.n
            distance[first_hit] = si.t

            # Emission found by the previous vertex's BSDF sample (or by the camera ray).
            ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
            em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_delta)
            Le = beta * mis_weight(prev_pdf, em_pdf) * ds.emitter.eval(si, prev_pdf > 0)
            if dr.hint(self.hide_emitters, mode="scalar"):
                Le = dr.select(depth == 0, 0, Le)
            L += Le
            L_diffuse += diffuse_share * Le

            active_next = (depth + 1 < self.max_depth) & si.is_valid()
            bsdf = si.bsdf(ray)
            smooth = mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            split_here = active_next & smooth & ~split_done
            has_diffuse = split_here & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Diffuse)
            albedo[has_diffuse] = bsdf.eval_diffuse_reflectance(si, has_diffuse)

            # Next-event estimation and the BSDF sample in one BSDF call, as `path` does.
            active_em = active_next & smooth
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
            active_em &= ds.pdf != 0
            wo = si.to_local(ds.d)
            sample_1, sample_2 = sampler.next_1d(), sampler.next_2d()
            value_em, pdf_em, bs, bsdf_weight = bsdf.eval_pdf_sample(ctx, si, wo, sample_1, sample_2,
                                                                     active_next)
            weight_em = beta * em_weight * dr.select(ds.delta, 1, mis_weight(ds.pdf, pdf_em))
            L[active_em] += weight_em * value_em

            # At the split vertex only: the diffuse lobe's share of both estimates.
            value_em_diffuse = bsdf.eval(ctx_diffuse, si, wo, active_em & split_here)
            # f_d / f per channel for the BSDF sample (f = weight * pdf, as sample() returns
            # f / p); 0 for a delta sample, which is specular.
            split_sample = split_here & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            value_diffuse = bsdf.eval(ctx_diffuse, si, bs.wo, split_sample)
            value_all = bsdf_weight * bs.pdf
            # A BSDF whose eval ignores the lobe mask (Mitsuba's `principled` when loaded without
            # its wrapper: its diffuse-only and its diffuse-free evaluations both return the whole
            # BSDF) cannot be split: all of it is specular. Counted as diffuse, its glossy
            # highlights were divided by a base colour near 0 (demodulation) into values of 1e4.
            unsplittable = ignores_lobe_mask(value_em_diffuse, bsdf.eval(ctx_rest, si, wo, active_em & split_here),
                                             value_em)
            unsplittable |= ignores_lobe_mask(value_diffuse, bsdf.eval(ctx_rest, si, bs.wo, split_sample), value_all)
            L_diffuse[active_em] += weight_em * dr.select(split_here, dr.select(unsplittable, 0, value_em_diffuse),
                                                          diffuse_share * value_em)
            share = dr.clip(dr.select(value_all > 0, value_diffuse / value_all, 0), 0, 1)
            diffuse_share[split_here] = dr.select(split_sample & ~unsplittable, share, 0)
            split_done |= split_here

            # Follow the BSDF sample, with Russian roulette as in `path`.
            ray = si.spawn_ray(si.to_world(bs.wo))
            beta *= bsdf_weight
            eta *= bs.eta
            prev_si = mi.Interaction3f(si)
            prev_pdf = bs.pdf
            prev_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            depth[si.is_valid()] += 1
            beta_max = dr.max(beta)
            rr_active = depth >= self.rr_depth
            rr_prob = dr.minimum(beta_max * dr.square(eta), 0.95)
            beta[rr_active] *= dr.rcp(rr_prob)
            rr_continue = sampler.next_1d() < rr_prob
            active = active_next & (~rr_active | rr_continue) & (beta_max != 0)

        # A path that met a non-finite number contributes nothing: the box filter would average a
        # NaN/Inf into its pixel and no later sample could undo it (a negligible bias).
        finite = dr.all(dr.isfinite(L)) & dr.all(dr.isfinite(L_diffuse))
        L, L_diffuse = dr.select(finite, L, 0), dr.select(finite, L_diffuse, 0)
        channels = [L_diffuse[0], L_diffuse[1], L_diffuse[2],
                    albedo[0], albedo[1], albedo[2],
                    normal[0], normal[1], normal[2], distance]
        if dr.hint(self.moments, mode="scalar"):
            L_specular = L - L_diffuse
            for value in (L, L_diffuse, L_specular, albedo, normal):
                channels.append(dr.squared_norm(value))
            channels.append(dr.square(distance))
        return L, mi.Bool(True), channels


def load_xml_scene(path: str | None = None, text: str | None = None, **parameters):
    """A Mitsuba 3 XML scene (a file, or its text) as mi.load_file / mi.load_string would load it,
    with every `principled` BSDF in it replaced by its splittable wrapper (SplitPrincipledBSDF,
    the same parameters): the scene renders the same beauty and its diffuse lobe is split off."""
    config = mi.parser.ParserConfig(mi.variant())
    resolver = mi.file_resolver()
    search_path = [str(folder) for folder in resolver]
    if path is not None:   # as mi.load_file: the file's own folder first, for the files it names
        resolver.prepend(os.path.dirname(os.path.abspath(path)))
    try:
        state = (mi.parser.parse_file(config, path, **parameters) if path is not None
                 else mi.parser.parse_string(config, text, **parameters))
        for node in state.nodes:
            if node.props is not None and node.props.plugin_name() == "principled":
                node.props.set_plugin_name(PRINCIPLED_SPLIT_NAME)
        mi.parser.transform_all(config, state)
        return mi.parser.instantiate(config, state)
    finally:
        resolver.clear()
        for folder in search_path:
            resolver.append(folder)


def with_split_principled(scene_dict: dict) -> dict:
    """A copy of a mi.load_dict scene dict with every `principled` BSDF in it (at any depth)
    replaced by its splittable wrapper, as load_xml_scene does for XML scenes."""
    def replace(value):
        if isinstance(value, dict):
            value = {key: replace(item) for key, item in value.items()}
            if value.get("type") == "principled":
                value["type"] = PRINCIPLED_SPLIT_NAME
        return value
    return replace(scene_dict)


def register():
    mi.register_integrator(INTEGRATOR_NAME, lambda props: SplitPathIntegrator(props))
    mi.register_bsdf(PRINCIPLED_SPLIT_NAME, lambda props: SplitPrincipledBSDF(props))
