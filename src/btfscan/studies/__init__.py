"""Studies: experiments across the pipeline stages, and the tables and plots in the docs they write.

Each study composes the stages through their public API (materials, simulate, process,
reconstruct, evaluate) and sits above all of them; no stage imports a study.

- the quality table (:func:`quality_table`, ``btfscan quality-table``; paper §V, Fig. 6 middle
  column): every reference material × reconstruction method through the stores, scored by
  :func:`btfscan.evaluate.evaluate`;
- the method comparison (:func:`run_comparison`, ``btfscan compare-methods``): every method, with
  and without cosine handling, in memory against exact references, on the reference materials and
  the analytic population (:func:`population`);
- the rig design study (:func:`design_study`, ``btfscan design-study``): quality against the arm
  offset α and the measured elevations;
- processing accuracy (:func:`process_accuracy`, ``btfscan process-accuracy``): a processed slice set
  against the simulated capture's truth, end to end (:func:`end_to_end`) and as an error budget
  (:func:`error_budget`).

>>> from btfscan.studies import population, evaluate_population, KINDS
>>> texels = population(2, seed=0)
>>> len(texels) == 2 * len(KINDS)
True
"""

from btfscan.studies._compare import (
    COMPARE_METHODS,
    DEFAULT_METHODS,
    TUNED_MATERIALS,
    compare_materials,
    compare_methods,
    comparison_markdown,
    population_samples,
    compare_population,
    run_comparison,
    update_markdown as write_comparison_markdown,
)
from btfscan.studies._design import (
    DEFAULT_ALPHAS,
    DEFAULT_ELEVATION_PAIRS,
    design_markdown,
    design_plot,
    design_study,
    write_design,
)
from btfscan.studies._population import (
    KINDS,
    Texel,
    evaluate_population,
    model_params_of,
    population,
    random_texel,
    rig_sample_directions,
)
from btfscan.studies._lights import light_errors, light_markdown, light_study, write_light_docs
from btfscan.studies._process_accuracy import (
    TARGETS as ACCURACY_TARGETS,
    accuracy as process_accuracy,
    area_resample,
    end_to_end,
    error_budget,
    model_images,
    target_summary,
    true_image_directions,
    write_docs_table as write_accuracy_table,
)
from btfscan.studies._quality import (
    default_work_dir,
    markdown_table as quality_markdown,
    quality_table,
    write_markdown as write_quality_markdown,
)
from btfscan.studies._samples import (
    check_settings,
    groups_of,
    material_sample_sets,
    material_samples,
    numba_threads,
    score,
)

__all__ = [
    "light_errors", "light_markdown", "light_study", "write_light_docs",
    "ACCURACY_TARGETS",
    "COMPARE_METHODS",
    "DEFAULT_ALPHAS",
    "DEFAULT_ELEVATION_PAIRS",
    "DEFAULT_METHODS",
    "KINDS",
    "TUNED_MATERIALS",
    "Texel",
    "area_resample",
    "check_settings",
    "compare_materials",
    "compare_methods",
    "comparison_markdown",
    "default_work_dir",
    "design_markdown",
    "design_plot",
    "design_study",
    "end_to_end",
    "error_budget",
    "evaluate_population",
    "groups_of",
    "material_sample_sets",
    "material_samples",
    "model_images",
    "model_params_of",
    "numba_threads",
    "population",
    "population_samples",
    "compare_population",
    "process_accuracy",
    "quality_markdown",
    "quality_table",
    "random_texel",
    "rig_sample_directions",
    "run_comparison",
    "score",
    "target_summary",
    "true_image_directions",
    "write_accuracy_table",
    "write_comparison_markdown",
    "write_design",
    "write_quality_markdown",
]
