site_name: toolbox
site_description: Build, script and certify belief-space safety filters for robots that interact with people.
docs_dir: docs
strict: true

validation:
  anchors: warn
  unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - toc.follow

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences

# MathJax is loaded by the reader's browser; building the site needs no network.
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            members_order: source
            show_root_heading: true
            docstring_options:
              # Duck-typed parameters (V, π^shield, regions, certificates) are deliberately unannotated;
              # their docstrings describe them in prose. Unknown parameter names still fail the build.
              warn_missing_types: false

nav:
  - Home: index.md
  - Concepts:
      - The information state: concepts/information-state.md
      - Safety filters: concepts/filters.md
      - Verification (DirectCP and JIST): concepts/verification.md
      - Interval bounds and the certified early exit: concepts/interval-bounds.md
      - Synthesis of V, π^shield, the adversary and h_L: concepts/synthesis.md
      - Exact oracles and sign errors: concepts/oracle.md
      - Opponents (league, search, best response): concepts/opponents.md
      - Scenario variants and opponent models: concepts/regimes.md
      - Layers and the CI gates: concepts/layers.md
      - Architecture of the package: concepts/architecture.md
  - How-to guides:
      - Script filter variants: howto/script-filter-variants.md
      - Bring your own system, from declaration to certificate: howto/bring-your-own-system.md
      - Verify your own system: howto/verify-your-own-system.md
      - Keep certificates from regressing in CI: howto/certificate-regression.md
      - Scale out verification: howto/scale-out.md
      - Retrain the networks: howto/retrain.md
      - Export V and the switch filter to CasADi and C: howto/export.md
      - Put the safety constraint inside an MPC: howto/mpc.md
      - Run a filter in a gymnasium environment: howto/gymnasium.md
  - Results: results.md
  - Reliability: reliability.md
  - Provenance and validity at scale: provenance.md
  - Deviations from the paper and spec: deviations.md
  - API reference:
      - Symbolic models:
          - toolbox.symbolic.lowering: api/symbolic-lowering.md
          - toolbox.symbolic.intervals: api/symbolic-intervals.md
          - toolbox.symbolic.blocks: api/symbolic-blocks.md
          - toolbox.symbolic.adapters and boxes: api/symbolic-adapters.md
          - toolbox.checks: api/checks.md
          - toolbox.streams: api/streams.md
          - toolbox.pools: api/pools.md
          - toolbox.scenario_options: api/scenario_options.md
      - Dynamics:
          - toolbox.dynamics.system: api/dynamics-system.md
          - toolbox.dynamics.joint: api/dynamics-joint.md
          - toolbox.dynamics.bicycle: api/dynamics-bicycle.md
          - toolbox.dynamics.particle: api/dynamics-particle.md
      - Belief:
          - toolbox.belief.hypotheses: api/belief-hypotheses.md
          - Kalman filters and noisy sensing: api/belief-kalman.md
      - Scenarios:
          - toolbox.scenarios.base: api/scenarios-base.md
          - toolbox.scenarios.declaration: api/scenarios-declaration.md
          - toolbox.scenarios.bounds: api/scenarios-bounds.md
          - toolbox.scenarios.capabilities: api/scenarios-capabilities.md
          - toolbox.scenarios.presentation: api/scenarios-presentation.md
          - toolbox.scenarios.networks: api/scenarios-networks.md
          - toolbox.scenarios.vehicle_pedestrian: api/scenarios-vehicle_pedestrian.md
          - toolbox.scenarios.corridor: api/scenarios-corridor.md
      - Networks:
          - toolbox.networks.modules: api/networks-modules.md
          - toolbox.networks.artifacts: api/networks-artifacts.md
          - toolbox.networks.bounds: api/networks-bounds.md
          - toolbox.networks.export: api/networks-export.md
          - toolbox.networks.bundle: api/networks-bundle.md
          - toolbox.networks.resolve: api/networks-resolve.md
      - Filters:
          - toolbox.filters.protocol: api/filters-protocol.md
          - toolbox.filters.switch: api/filters-switch.md
          - toolbox.filters.maxmin: api/filters-maxmin.md
          - toolbox.filters.fallback: api/filters-fallback.md
          - toolbox.filters.gameplay: api/filters-gameplay.md
          - toolbox.filters.qp: api/filters-qp.md
          - toolbox.filters.qp_solvers: api/filters-qp_solvers.md
          - toolbox.filters.kernel: api/filters-kernel.md
          - toolbox.filters.numerics: api/filters-numerics.md
          - toolbox.filters.online: api/filters-online.md
          - toolbox.filters.refinement: api/filters-refinement.md
          - toolbox.filters.verified: api/filters-verified.md
          - toolbox.filters.early_exit: api/filters-early_exit.md
      - Rollouts:
          - toolbox.rollout.closed_loop: api/rollout-closed_loop.md
          - toolbox.rollout.opponents: api/rollout-opponents.md
          - toolbox.rollout.league: api/rollout-league.md
      - Conformal verification:
          - toolbox.conformal.bounds: api/conformal-bounds.md
          - toolbox.conformal.certificate: api/conformal-certificate.md
          - toolbox.identity: api/identity.md
          - toolbox.conformal.regions: api/conformal-regions.md
          - toolbox.conformal.verify: api/conformal-verify.md
          - toolbox.conformal.certification: api/conformal-certification.md
          - toolbox.conformal.sampler: api/conformal-sampler.md
          - toolbox.conformal.shards: api/conformal-shards.md
          - toolbox.conformal.league_shards: api/conformal-league_shards.md
          - toolbox.conformal.ray_executor: api/conformal-ray_executor.md
          - toolbox.conformal.checkpoint: api/conformal-checkpoint.md
          - toolbox.conformal.studies: api/conformal-studies.md
          - toolbox.conformal.rejection: api/conformal-rejection.md
      - Deployment:
          - toolbox.deploy.casadi_filter: api/deploy-casadi_filter.md
          - toolbox.deploy.casadi_intervals: api/deploy-casadi_intervals.md
          - toolbox.deploy.codegen: api/deploy-codegen.md
          - toolbox.deploy.mpc: api/deploy-mpc.md
          - toolbox.deploy.gym: api/deploy-gym.md
          - toolbox.deploy.identity: api/deploy-identity.md
      - Synthesis:
          - toolbox.synthesis.value_iteration: api/synthesis-value_iteration.md
          - toolbox.synthesis.targets: api/synthesis-targets.md
          - toolbox.synthesis.policies: api/synthesis-policies.md
          - toolbox.synthesis.best_response: api/synthesis-best_response.md
          - toolbox.synthesis.inference_score: api/synthesis-inference_score.md
          - toolbox.synthesis.pipeline: api/synthesis-pipeline.md
          - toolbox.synthesis.presets: api/synthesis-presets.md
          - toolbox.synthesis.stages: api/synthesis-stages.md
          - toolbox.synthesis.keys: api/synthesis-keys.md
          - toolbox.synthesis.scripted_opponents: api/synthesis-scripted_opponents.md
          - toolbox.synthesis.oracle: api/synthesis-oracle.md
          - toolbox.synthesis.sign_errors: api/synthesis-sign_errors.md
          - toolbox.synthesis.conservative: api/synthesis-conservative.md
          - toolbox.synthesis.diagnostics: api/synthesis-diagnostics.md
          - toolbox.synthesis.selection: api/synthesis-selection.md
